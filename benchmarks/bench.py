"""Speed / compute / memory benchmark: SimVLA against LeRobot's SmolVLA and X-VLA, at real size.

    python benchmarks/bench.py [--device cpu|cuda] [--repeats N] [--quick] [--json out.json]

Every model is built offline with random weights at its real size (weights do not change the
timings): SimVLA on SmolVLM-500M (Idefics3: SigLIP-B/16 + SmolLM2-360M) with the small and the
large action head, LeRobot's SmolVLA on SmolVLM2-500M (its default) and X-VLA on Florence-2-large
(the X-VLA checkpoints' backbone). All get the same observation: two 384 px camera views, an
8-d state and one instruction; each policy then does its own resizing and tokenising
(SmolVLA pads images to 512 px; SimVLA pads text to 50 tokens, X-VLA to 64).

Measured in one run, on one machine:
  * per-chunk latency of `predict_action_chunk` (median of N after a warm-up), rows interleaved
    so that a busy neighbour slows every row alike; per executed action = chunk / n_action_steps;
  * GFLOP per chunk: an analytic model for SimVLA (`simvla_flops`, below) and, for every policy,
    torch's FLOP counter with the math SDPA kernel (so attention is counted; CPU's fused SDPA
    kernel is invisible to the counter); achieved GFLOP/s against a 2048^3 GEMM in the same run;
  * one training step at batch 8 (forward, backward, grad clip, the policy's optimizer preset),
    each policy in its own subprocess so the peak memory (RSS on CPU, max_memory_allocated on
    CUDA) of one does not leak into another.

bf16 rows: SimVLA uses its own switch (`inference_autocast_bf16`, autocast); X-VLA its
`dtype="bfloat16"` (whole model cast); SmolVLA has no switch, so its VLM + expert are cast
(as `load_vlm_weights=True` does). Training is fp32 unless the row says bf16 (autocast, what
`lerobot-train` does with `--policy.dtype=bfloat16`).
"""

import os
import sys

if __name__ == "__main__" and os.environ.get("OMP_WAIT_POLICY") != "PASSIVE":
    # A spinning OpenMP runtime stalls every op 10-20x on a shared 2-core machine. libgomp reads the
    # variable when torch loads it, so re-exec if something imported torch before this line.
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    if "torch" in sys.modules:
        os.execv(sys.executable, [sys.executable, __file__, *sys.argv[1:]])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import gc  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

TASK = "put the black bowl on the plate"
CAMERAS = ("observation.images.image", "observation.images.image2")
IMAGE_SIZE, STATE_DIM, ACTION_DIM, TRAIN_BATCH = 384, 8, 7, 8

# Rows: (label, family, SimVLA config overrides). SmolVLA/X-VLA use their LeRobot defaults.
SIMVLA_VARIANTS = {
    "SimVLA-S": dict(head_size="small"),
    "SimVLA-S prefix-cache": dict(head_size="small", context_attends_actions=False),
    "SimVLA-L": dict(head_size="large"),
    "SimVLA-L prefix-cache": dict(head_size="large", context_attends_actions=False),
    "SimVLA-S compiled": dict(head_size="small", compile_model=True),  # VLM encode + velocity, inductor
    "SimVLA-L compiled": dict(head_size="large", compile_model=True),
    "SimVLA-S cuda-graph": dict(head_size="small", cuda_graph=True),  # --device cuda only
    "SimVLA-L cuda-graph": dict(head_size="large", cuda_graph=True),
}
CUDA_ONLY = {lb for lb, overrides in SIMVLA_VARIANTS.items() if overrides.get("cuda_graph")}
# A graph replay or compiled kernels dispatch no aten ops for the FLOP counter: those rows use the model.
NOT_COUNTED = CUDA_ONLY | {lb for lb, overrides in SIMVLA_VARIANTS.items() if overrides.get("compile_model")}
BASELINES = ("SmolVLA", "X-VLA")
# Training-memory options (`--memory-options`), each a set of SimVLA config overrides; same math.
MEMORY_OPTIONS = {
    "checkpointing": dict(gradient_checkpointing=True),
    "fused AdamW": dict(optimizer_fused=True),
}
PAPER_DEFAULT = "SimVLA-L"  # the config's defaults: large head (T6)


# ====================================================================================================
# FLOP model (SimVLA). Counted: matrix multiplies only, 2 FLOP per multiply-add. A linear layer
# i -> o on n tokens costs 2·n·i·o; attention with n_q queries over n_k keys, total width w
# (heads × head_dim), costs 2·n_q·n_k·w for QKᵀ plus the same for A·V. Ignored (<1 %): norms,
# activations, softmax, rotary, embedding lookups, residual adds. Padded text tokens and masked
# keys are counted: the kernels compute them. The LM is causal, but SDPA with a mask computes the
# full square, so it is counted full.
# ====================================================================================================
def _linear(n, i, o):
    return 2 * n * i * o


def _attention(n_q, n_k, width):
    return 4 * n_q * n_k * width


def _vit_layer(n, d, ff):  # SigLIP: q, k, v, o + 2-layer MLP
    return 4 * _linear(n, d, d) + _linear(n, d, ff) + _linear(n, ff, d) + _attention(n, n, d)


def _llama_layer(n, d, heads, kv_heads, head_dim, ff):  # GQA attention + gated (SwiGLU) MLP
    q, kv = heads * head_dim, kv_heads * head_dim
    return (
        _linear(n, d, q)
        + 2 * _linear(n, d, kv)
        + _linear(n, q, d)
        + 3 * _linear(n, d, ff)
        + _attention(n, n, q)
    )


def _head_block(n_q, n_k, d, mlp):  # SimVLA Block: fused qkv, proj, 2-layer MLP; queries n_q, keys n_k
    return (
        _linear(n_q, d, 3 * d)
        + _linear(n_q, d, d)
        + _linear(n_q, d, mlp)
        + _linear(n_q, mlp, d)
        + _attention(n_q, n_k, d)
    )


def simvla_flops(cfg, vlm_config, n_views: int) -> dict[str, float]:
    """FLOP of one `predict_action_chunk` (batch 1) of a SimVLA on a SmolVLM/Idefics3 backbone.

    Tokens: each view gives (S/p)² SigLIP patches, pixel-shuffled to (S/p)²/r² LM tokens; the LM sees
    [views | text] (text padded to tokenizer_max_length); the head sees [H action tokens | those L
    context tokens] (conditioning="concat"). context_attends_actions=False runs the context stream
    through the head once (keys/values cached) and each Euler step only the H action tokens.
    """
    if cfg.conditioning != "concat":
        raise NotImplementedError("the FLOP model covers conditioning='concat' only")
    v, t = vlm_config.vision_config, vlm_config.text_config
    p, r = v.patch_size, vlm_config.scale_factor
    n_patch = (cfg.image_size // p) ** 2
    n_view_tokens = n_patch // r**2
    vision = n_views * (
        _linear(n_patch, 3 * p * p, v.hidden_size)  # patch-embedding conv
        + v.num_hidden_layers * _vit_layer(n_patch, v.hidden_size, v.intermediate_size)
    )
    connector = n_views * _linear(n_view_tokens, v.hidden_size * r * r, t.hidden_size)
    n_ctx = n_views * n_view_tokens + cfg.tokenizer_max_length
    head_dim = getattr(t, "head_dim", None) or t.hidden_size // t.num_attention_heads
    lm = t.num_hidden_layers * _llama_layer(
        n_ctx, t.hidden_size, t.num_attention_heads, t.num_key_value_heads, head_dim, t.intermediate_size
    )
    d, h, depth = cfg.head_hidden_size, cfg.chunk_size, cfg.head_depth
    mlp = int(d * cfg.head_mlp_ratio)
    context_proj = _linear(n_ctx, t.hidden_size, d)
    io = _linear(h, cfg.action_dim + cfg.state_dim + cfg.head_time_dim, d) + _linear(h, d, cfg.action_dim)
    if cfg.context_attends_actions:
        prefix, step = 0, depth * _head_block(h + n_ctx, h + n_ctx, d, mlp) + io
    else:
        prefix = depth * _head_block(n_ctx, n_ctx, d, mlp)
        step = depth * _head_block(h, h + n_ctx, d, mlp) + io
    parts = {
        "vision": vision,
        "connector": connector,
        "lm": lm,
        "head_context": context_proj + prefix,
        "head_per_step": step,
        "head_all_steps": cfg.num_inference_steps * step,
    }
    parts["total"] = vision + connector + lm + parts["head_context"] + parts["head_all_steps"]
    parts["lm_tokens"], parts["head_tokens"] = n_ctx, h + n_ctx
    return parts


def counted_flops(fn) -> tuple[float, object]:
    """torch's FLOP counter with the math SDPA kernel, so attention matmuls are visible to it."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with sdpa_kernel(SDPBackend.MATH), counter:
        out = fn()
    return counter.get_total_flops(), out


# ====================================================================================================
# Offline assets: VLM configs (no weights) + tokenizers + SmolVLA's processor
# ====================================================================================================
def build_assets(root: Path) -> dict[str, Path]:
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor
    from transformers.models.smolvlm.processing_smolvlm import DEFAULT_CHAT_TEMPLATE

    from lerobot_policy_simvla.tools import offline_vlm as ov

    image_tokens = ["<global-img>", "<fake_token_around_image>", "<image>", "<end_of_utterance>"]
    smol_tok = ov.byte_tokenizer(
        ["<|endoftext|>", "<|im_start|>", "<|im_end|>"],
        image_tokens,
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|im_end|>",
        unk_token="<|endoftext|>",
        extra_special_tokens={
            "global_image_token": "<global-img>",
            "fake_image_token": "<fake_token_around_image>",
            "image_token": "<image>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    image_id = smol_tok.convert_tokens_to_ids("<image>")
    dirs = {
        "simvla_vlm": root / "smolvlm_500m",
        "smolvla_vlm": root / "smolvlm2_500m",
        "xvla_tok": root / "bart_tok",
    }
    # SimVLA's default backbone, SmolVLM-500M-Instruct (Idefics3).
    ov.smolvlm_500m_config().save_pretrained(dirs["simvla_vlm"])
    smol_tok.save_pretrained(dirs["simvla_vlm"])
    # SmolVLA's default backbone, SmolVLM2-500M-Video-Instruct: the same architecture as model_type smolvlm.
    # SmolVLA reads config + processor from vlm_model_name even with load_vlm_weights=False.
    SmolVLMConfig(
        text_config=dict(ov.SMOLVLM_500M_TEXT),
        vision_config=dict(ov.SMOLVLM_500M_VISION),
        scale_factor=4,
        image_token_id=image_id,
        tie_word_embeddings=False,
        pad_token_id=2,
    ).save_pretrained(dirs["smolvla_vlm"])
    image_processor = SmolVLMImageProcessor(
        do_image_splitting=False, size={"longest_edge": 512}, max_image_size={"longest_edge": 512}
    )
    SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=smol_tok,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=64,
        chat_template=DEFAULT_CHAT_TEMPLATE,
    ).save_pretrained(dirs["smolvla_vlm"])
    ov.byte_tokenizer(
        ["<s>", "<pad>", "</s>", "<unk>"],
        ["<image>"],
        bos_token="<s>",
        eos_token="</s>",
        pad_token="<pad>",
        unk_token="<unk>",
    ).save_pretrained(dirs["xvla_tok"])
    return dirs


def _features():
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE)) for k in CAMERAS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}


def _dummy_stats():
    def vec(d):
        return {
            "mean": torch.zeros(d),
            "std": torch.ones(d),
            "min": -torch.ones(d),
            "max": torch.ones(d),
            "q01": -torch.ones(d),
            "q99": torch.ones(d),
            "q10": -torch.ones(d),
            "q90": torch.ones(d),
        }

    stats = {"observation.state": vec(STATE_DIM), "action": vec(ACTION_DIM)}
    for k in CAMERAS:
        stats[k] = {
            "mean": torch.full((3, 1, 1), 0.5),
            "std": torch.full((3, 1, 1), 0.25),
            "min": torch.zeros(3, 1, 1),
            "max": torch.ones(3, 1, 1),
        }
    return stats


def raw_observation(batch: int, chunk: int | None = None, seed: int = 0) -> dict:
    """What the policy preprocessor receives: float images in [0, 1], state, task; plus actions for
    training."""
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.rand(batch, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g) for k in CAMERAS}
    obs["observation.state"] = torch.randn(batch, STATE_DIM, generator=g)
    obs["task"] = [TASK] * batch
    if chunk is not None:
        obs["action"] = torch.rand(
            batch, chunk, ACTION_DIM, generator=g
        )  # in [0, 1]: valid for X-VLA's BCE dims
        obs["action_is_pad"] = torch.zeros(batch, chunk, dtype=torch.bool)
    return obs


# ====================================================================================================
# Building the policies
# ====================================================================================================
def build_policy(label: str, device: str, assets: dict[str, Path], options=()):
    """(policy, preprocessor) for a row label, random weights, in eval mode on `device`; `options` are
    MEMORY_OPTIONS names (SimVLA only)."""
    from lerobot.policies.factory import make_pre_post_processors

    inputs, outputs = _features()
    common = dict(device=device, input_features=inputs, output_features=outputs)
    if label in SIMVLA_VARIANTS:
        from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy

        overrides = {k: v for name in options for k, v in MEMORY_OPTIONS[name].items()}
        cfg = SimVLAConfig(
            vlm_model_name=str(assets["simvla_vlm"]),
            load_vlm_weights=False,
            **common,
            **SIMVLA_VARIANTS[label],
            **overrides,
        )
        policy = SimVLAPolicy(cfg)
    elif label == "SmolVLA":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        cfg = SmolVLAConfig(vlm_model_name=str(assets["smolvla_vlm"]), load_vlm_weights=False, **common)
        policy = SmolVLAPolicy(cfg)
    elif label == "X-VLA":
        from lerobot.policies.xvla.configuration_xvla import XVLAConfig
        from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

        from lerobot_policy_simvla.tools.offline_vlm import florence2_config

        cfg = XVLAConfig(
            florence_config=florence2_config("large").to_dict(),
            tokenizer_name=str(assets["xvla_tok"]),
            **common,
        )
        policy = XVLAPolicy(cfg)
    else:
        raise ValueError(label)
    policy.to(device).eval()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=_dummy_stats())
    return policy, pre


def set_bf16(label: str, policy) -> str:
    """Switch a built policy to its bf16 inference mode; returns how."""
    if label in SIMVLA_VARIANTS:
        policy.config.inference_autocast_bf16 = True
        return "weights cast to bf16 at the first chunk (inference_autocast_bf16)"
    if label == "X-VLA":
        policy.config.dtype = "bfloat16"
        policy.model._apply_dtype()
        return "weights cast (dtype=bfloat16)"
    policy.model.vlm_with_expert.to(torch.bfloat16)
    return "VLM + expert cast to bf16"


def n_params(module, trainable_only=False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def gemm_gflops(device: str, n: int = 2048) -> dict[str, dict[str, float]]:
    out, reps = {}, 50 if device.startswith("cuda") else 5
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
        a @ b
        times = []
        for _ in range(reps):
            _sync(device)
            t = time.perf_counter()
            a @ b
            _sync(device)
            times.append(time.perf_counter() - t)
        out[name] = {"best": 2 * n**3 / min(times) / 1e9, "median": 2 * n**3 / statistics.median(times) / 1e9}
    return out


# ====================================================================================================
# Inference
# ====================================================================================================
def top_ops(fn, n: int = 8) -> str:
    """torch.profiler's top ops of one call by self CPU time (compiled code shows as its fused kernels)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    lines = ["| op | self CPU ms | % | calls |", "|---|---|---|---|"]
    for e in events[:n]:
        ms, share = e.self_cpu_time_total / 1e3, 100 * e.self_cpu_time_total / total
        lines.append(f"| `{e.key[:70]}` | {ms:.0f} | {share:.0f} % | {e.count} |")
    return "\n".join(lines)


def run_inference(labels, device, assets, repeats, log, profile=()) -> dict:
    rows = {}
    policies = {}
    raw = raw_observation(1)
    simvla_vlm = None  # one VLM copy for every SimVLA row: random weights do not change the timings
    for label in labels:
        t = time.perf_counter()
        policy, pre = build_policy(label, device, assets)
        if label in SIMVLA_VARIANTS:
            if simvla_vlm is None:
                simvla_vlm = policy.model.vlm
            policy.model.vlm = simvla_vlm
            gc.collect()
        batch = pre({k: (v.clone() if torch.is_tensor(v) else list(v)) for k, v in raw.items()})
        policies[label] = (policy, batch)
        cfg = policy.config
        rows[label] = {
            "params_total": n_params(policy),
            "params_trainable": n_params(policy, trainable_only=True),
            "chunk_size": cfg.chunk_size,
            "n_action_steps": cfg.n_action_steps,
            "build_s": time.perf_counter() - t,
        }
        if label in SIMVLA_VARIANTS:
            rows[label]["flop_model"] = simvla_flops(cfg, policy.vlm_config, len(CAMERAS))
        log(
            f"built {label}: {rows[label]['params_total'] / 1e6:.1f} M params "
            f"in {rows[label]['build_s']:.0f} s"
        )

    def chunk(label):
        policy, batch = policies[label]
        policy.reset()
        with torch.no_grad():
            return policy.predict_action_chunk(dict(batch))

    def timed(label):
        _sync(device)
        t = time.perf_counter()
        out = chunk(label)
        _sync(device)
        return time.perf_counter() - t, out

    for precision in ("fp32", "bf16"):
        for label in labels:  # warm-up (fp32: under the FLOP counter)
            row = rows[label]
            if precision == "bf16":
                row["bf16_mode"] = set_bf16(label, policies[label][0])
            if precision == "fp32" and label not in NOT_COUNTED:
                flops, out = counted_flops(lambda label=label: chunk(label))
                row["flop_counted"] = flops
            else:
                out = chunk(label)
            if not torch.isfinite(out.float()).all():
                raise RuntimeError(f"{label} {precision}: non-finite actions")
            row["action_shape"] = tuple(out.shape)
        times = {label: [] for label in labels}
        for r in range(repeats):  # interleaved: one chunk of every row per round
            for label in labels:
                times[label].append(timed(label)[0])
            log(
                f"{precision} round {r + 1}/{repeats}: "
                + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items())
            )
        for label in labels:
            rows[label][precision] = {
                "median_s": statistics.median(times[label]),
                "min_s": min(times[label]),
                "max_s": max(times[label]),
                "all_s": times[label],
            }
        for label in (lb for lb in profile if lb in labels):
            rows[label].setdefault("profile", {})[precision] = top_ops(lambda label=label: chunk(label))
    policies.clear()
    gc.collect()
    return rows


# ====================================================================================================
# Training (one subprocess per row)
# ====================================================================================================
def _rss_gb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


def _available_gb():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    return float("inf")


def train_worker(spec: dict) -> dict:
    """Runs in its own process: build, one warm-up step, `steps` timed steps; peak memory of this process."""
    device, out_path = spec["device"], Path(spec["out"])
    res = {
        "label": spec["label"],
        "precision": spec["precision"],
        "options": spec["options"],
        "phase": "build",
    }
    if device == "cpu":  # abort ourselves rather than let the kernel's OOM killer pick a neighbour's process
        cap = min(spec["mem_cap_gb"], 0.9 * (_available_gb() + _rss_gb()))
        res["mem_cap_gb"] = cap

        def watch():
            while True:
                if _rss_gb() > cap:
                    res.update(status="OOM", detail=f"RSS > {cap:.1f} GB cap during {res['phase']}")
                    out_path.write_text(json.dumps(res))
                    os._exit(3)
                time.sleep(0.05)

        threading.Thread(target=watch, daemon=True).start()
    torch.manual_seed(0)
    policy, pre = build_policy(
        spec["label"], device, {k: Path(v) for k, v in spec["assets"].items()}, spec["options"]
    )
    if spec["precision"] == "bf16" and spec["label"] == "X-VLA":  # X-VLA's own bf16: the whole model in bf16
        res["bf16_mode"] = set_bf16(spec["label"], policy)
    res["rss_after_build_gb"] = _rss_gb() if device == "cpu" else None
    cfg = policy.config
    batch = pre(raw_observation(TRAIN_BATCH, chunk=cfg.chunk_size))
    preset = cfg.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    params = [p for g in optimizer.param_groups for p in g["params"]]
    autocast = torch.autocast(
        torch.device(device).type, dtype=torch.bfloat16, enabled=spec["precision"] == "bf16"
    )
    policy.train()

    def step():
        _sync(device)
        t = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        res["phase"] = "forward"
        with autocast:
            loss, _ = policy.forward(dict(batch))
        res["phase"] = "backward"
        loss.backward()
        res["phase"] = "optimizer"
        _sync(device)
        t_opt = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, preset.grad_clip_norm)
        optimizer.step()
        _sync(device)
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite loss {loss}")
        return time.perf_counter() - t, time.perf_counter() - t_opt

    res["warmup_s"] = step()[0] if spec["warmup"] else None
    res["steps_s"], res["optimizer_s"] = map(list, zip(*(step() for _ in range(spec["steps"])), strict=True))
    res["step_median_s"] = statistics.median(res["steps_s"])
    res["optimizer_median_s"] = statistics.median(res["optimizer_s"])
    if device == "cpu":
        res["peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
        res["peak_kind"] = "peak RSS of the process (build included)"
    else:
        res["peak_gb"] = torch.cuda.max_memory_allocated() / 2**30
        res["peak_kind"] = "torch.cuda.max_memory_allocated"
    res.update(status="ok", phase="done", params_trainable=sum(p.numel() for p in params))
    out_path.write_text(json.dumps(res))
    return res


def run_training(jobs, device, assets, steps, warmup, mem_cap_gb, workdir: Path, log) -> dict:
    """jobs: (label, precision, options) tuples, also the keys of the result."""
    results = {}
    for label, precision, options in jobs:
        out = workdir / f"train_{len(results)}.json"
        spec = dict(
            label=label,
            precision=precision,
            options=list(options),
            device=device,
            steps=steps,
            warmup=warmup,
            mem_cap_gb=mem_cap_gb,
            out=str(out),
            assets={k: str(v) for k, v in assets.items()},
        )
        t = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, __file__, "--_train-worker", json.dumps(spec)],
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"},
        )
        if out.is_file():
            res = json.loads(out.read_text())
        else:
            tail = (proc.stderr or proc.stdout)[-600:].strip()
            oom = proc.returncode in (-9, 137) or "out of memory" in tail.lower()
            res = {"status": "OOM" if oom else "failed", "detail": f"exit {proc.returncode}: {tail}"}
        res["wall_s"] = time.perf_counter() - t
        results[(label, precision, options)] = res
        log(
            f"train {label} {precision} {' + '.join(options)}: {res['status']}"
            + (
                f", step {res['step_median_s']:.1f} s, peak {res['peak_gb']:.1f} GB"
                if res["status"] == "ok"
                else f" ({res.get('detail', '')[:300]})"
            )
        )
    return results


# ====================================================================================================
# Report
# ====================================================================================================
def _ratio(a, b):
    return f"{a / b:.2f}×" if a and b else "—"


def _train_cells(tr) -> tuple[str, str]:
    if tr["status"] == "ok":
        return f"{tr['step_median_s']:.1f}", f"{tr['peak_gb']:.1f}"
    return tr["status"], (
        f"> {tr['mem_cap_gb']:.1f}" if tr["status"] == "OOM" and "mem_cap_gb" in tr else "—"
    )


def table(rows, train, gemm, labels) -> str:
    head = [
        "policy",
        "prec.",
        "params M (trainable)",
        "GFLOP/chunk",
        "counted",
        "chunk s (min–max)",
        "per action ms",
        "chunk ×SmolVLA",
        "per action ×SmolVLA",
        "GFLOP/s",
        "% GEMM peak",
        "train step s (b=8)",
        "train ×SmolVLA",
        "peak mem GB",
        "mem ×SmolVLA",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for precision in ("fp32", "bf16"):
        ref = rows.get("SmolVLA", {}).get(precision)
        ref_train = train.get(("SmolVLA", precision, ()), {})
        for label in labels:
            row, m = rows[label], rows[label][precision]
            counted = row["flop_counted"] / 1e9 if "flop_counted" in row else None
            gflop = row["flop_model"]["total"] / 1e9 if "flop_model" in row else counted
            per_action = m["median_s"] / row["n_action_steps"]
            ref_action = ref["median_s"] / rows["SmolVLA"]["n_action_steps"] if ref else None
            achieved = gflop / m["median_s"]
            tr = train.get((label, precision, ()))
            tr_s, tr_mem = _train_cells(tr) if tr else ("—", "—")
            both_ok = tr is not None and tr["status"] == "ok" and ref_train.get("status") == "ok"
            tr_ratio = _ratio(tr["step_median_s"], ref_train["step_median_s"]) if both_ok else "—"
            mem_ratio = _ratio(tr["peak_gb"], ref_train["peak_gb"]) if both_ok else "—"
            lines.append(
                "| "
                + " | ".join(
                    [
                        label,
                        precision,
                        f"{row['params_total'] / 1e6:.0f} ({row['params_trainable'] / 1e6:.0f})",
                        f"{gflop:.0f}" + ("" if "flop_model" in row else "*"),
                        "—" if counted is None else f"{counted:.0f}",
                        f"{m['median_s']:.2f} ({m['min_s']:.2f}–{m['max_s']:.2f})",
                        f"{per_action * 1e3:.0f}",
                        _ratio(m["median_s"], ref and ref["median_s"]),
                        _ratio(per_action, ref_action),
                        f"{achieved:.0f}",
                        f"{100 * achieved / gemm[precision]['best']:.0f} %",
                        tr_s,
                        tr_ratio,
                        tr_mem,
                        mem_ratio,
                    ]
                )
                + " |"
            )
    return "\n".join(lines)


def memory_table(train) -> str:
    """One row per (precision, options) of the paper-default model. Ratios are against the first row of
    the same precision that fit in memory (marked "ref"), so an option's effect shows even when "none"
    runs out."""
    head = (
        "| model | prec. | options | train step s (b=8) | of it: clip + AdamW s | peak mem GB | step ×ref "
        "| mem ×ref |"
    )
    lines, refs = [head, "|" + "---|" * 8], {}
    for (label, precision, options), tr in train.items():
        if tr["status"] == "ok":
            refs.setdefault(precision, tr)
        ref = refs.get(precision)
        step, mem = _train_cells(tr)
        ratios = (
            (_ratio(tr["step_median_s"], ref["step_median_s"]), _ratio(tr["peak_gb"], ref["peak_gb"]))
            if tr["status"] == "ok"
            else ("—", "—")
        )
        name = " + ".join(options) or "none"
        opt = f"{tr['optimizer_median_s']:.2f}" if tr["status"] == "ok" else "—"
        lines.append(
            f"| {label} | {precision} | {name}{' (ref)' if tr is ref else ''} | {step} | {opt} | {mem} | "
            f"{ratios[0]} | {ratios[1]} |"
        )
    return "\n".join(lines)


def machine_info(device) -> dict:
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor(),
        "cores": os.cpu_count(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        info["cpu"] = next(
            (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), info["cpu"]
        )
    with contextlib.suppress(OSError):
        info["mem_total_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name()
    return info


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument(
        "--repeats", type=int, default=None, help="timed chunks per row (default 5, --quick 1)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 1 repeat; training only SimVLA-S and SmolVLA (fp32), 1 step, no warm-up",
    )
    parser.add_argument(
        "--train-steps", type=int, default=None, help="timed training steps after 1 warm-up (2)"
    )
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument(
        "--rows", default=None, help="comma-separated row labels to run (default: all; SmolVLA always runs)"
    )
    parser.add_argument(
        "--memory-options",
        action="store_true",
        help=f"only training: {PAPER_DEFAULT} at batch {TRAIN_BATCH} in fp32 and bf16 with every "
        f"combination of {list(MEMORY_OPTIONS)}",
    )
    parser.add_argument(
        "--mem-cap-gb",
        type=float,
        default=19.0,
        help="CPU: a training subprocess above this RSS (or 90 %% of free memory) stops as OOM",
    )
    parser.add_argument(
        "--profile",
        default="SimVLA-L,SimVLA-L compiled",
        help="rows whose predict path gets a torch.profiler table of top ops (comma-separated; '' for none)",
    )
    parser.add_argument(
        "--rollout",
        action="store_true",
        help="only the robot's view: real lerobot-rollout runs (sync, RTC) on the fake robot (rollout.py)",
    )
    parser.add_argument(
        "--fsdp",
        action="store_true",
        help=f"only training memory per process: {PAPER_DEFAULT} sharded with FSDP (fsdp_memory.py)",
    )
    parser.add_argument("--world-size", type=int, default=2, help="--fsdp: processes")
    parser.add_argument("--batch", type=int, default=TRAIN_BATCH, help="--fsdp: batch per process")
    parser.add_argument("--checkpointing", action="store_true", help="--fsdp: gradient checkpointing")
    parser.add_argument("--fps", type=int, default=10, help="--rollout: control rate")
    parser.add_argument("--duration", type=float, default=40.0, help="--rollout: seconds per run")
    parser.add_argument("--json", type=Path, default=None, help="also write every measurement here")
    parser.add_argument("--_train-worker", dest="train_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.train_worker:
        train_worker(json.loads(args.train_worker))
        return
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device visible")
    repeats = args.repeats or (1 if args.quick else 5)
    steps, warmup = args.train_steps or (1 if args.quick else 2), not args.quick
    if args.memory_options and args.skip_train:
        parser.error("--memory-options only trains: drop --skip-train")
    labels = [lb for lb in [*SIMVLA_VARIANTS, *BASELINES] if lb not in CUDA_ONLY or args.device == "cuda"]
    if args.rows:
        wanted = {*args.rows.split(","), "SmolVLA"}  # the reference of every ratio
        if unknown := wanted - set(labels):
            parser.error(f"--rows: unknown {sorted(unknown)}; choose from {labels}")
        labels = [lb for lb in labels if lb in wanted]
    not_trained = {
        lb: "trains like its concat row (same layers and tokens, only the attention mask differs)"
        for lb in labels
        if "prefix-cache" in lb
    }
    not_trained.update({lb: "an inference path" for lb in labels if lb in CUDA_ONLY})
    if args.skip_train:
        jobs, not_trained = [], dict.fromkeys(labels, "--skip-train")
    elif args.quick:
        jobs = [("SimVLA-S", "fp32", ()), ("SmolVLA", "fp32", ())]
        not_trained = {lb: "--quick" for lb in labels if lb not in ("SimVLA-S", "SmolVLA")}
    else:
        jobs = [(lb, p, ()) for p in ("fp32", "bf16") for lb in labels if lb not in not_trained]
    if args.memory_options:
        combos = [
            c for k in range(len(MEMORY_OPTIONS) + 1) for c in itertools.combinations(MEMORY_OPTIONS, k)
        ]
        jobs = [(PAPER_DEFAULT, p, c) for p in ("fp32", "bf16") for c in combos]
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.0f}s] {msg}", file=sys.stderr, flush=True)

    info = machine_info(args.device)
    info["load_avg_start"] = os.getloadavg()
    log(f"machine: {info}")
    if args.fsdp:
        import fsdp_memory

        with tempfile.TemporaryDirectory(prefix="simvla_fsdp_") as tmp:
            assets = build_assets(Path(tmp))
            results = fsdp_memory.run(
                assets, Path(tmp), args.world_size, args.batch, args.checkpointing, args.mem_cap_gb, log
            )
        print(
            f"\n{PAPER_DEFAULT} training step, batch {args.batch} per process, bf16 autocast, AdamW preset"
            f"{', gradient checkpointing' if args.checkpointing else ''}; 1 process, then {args.world_size} "
            f"under FSDP FULL_SHARD (gloo); {info['cpu']}, torch {info['torch']}\n"
        )
        print(fsdp_memory.table(results))
        if args.json:
            args.json.write_text(json.dumps({"machine": info, "fsdp": results}, indent=1, default=str))
        return
    if args.rollout:
        import rollout

        with tempfile.TemporaryDirectory(prefix="simvla_rollout_") as tmp:
            assets = build_assets(Path(tmp))
            results = rollout.run(assets, Path(tmp), args.fps, args.duration, log)
        info["load_avg_end"] = os.getloadavg()
        print(
            f"\nlerobot-rollout on the fake robot at {args.fps} fps for {args.duration:.0f} s per run, "
            f"random weights at real size, {info['cpu']}, {info['cores']} cores, torch {info['torch']}; "
            f"load avg start {info['load_avg_start'][0]:.1f}, end {info['load_avg_end'][0]:.1f}\n"
        )
        print(rollout.table(results, args.fps))
        if args.json:
            rows = {" ".join(k): v for k, v in results.items()}
            args.json.write_text(json.dumps({"machine": info, "rollout": rows}, indent=1, default=str))
        return
    gemm_start = gemm_gflops(args.device)
    log(f"GEMM 2048³: {gemm_start}")
    with tempfile.TemporaryDirectory(prefix="simvla_bench_") as tmp:
        assets = build_assets(Path(tmp))
        train = run_training(jobs, args.device, assets, steps, warmup, args.mem_cap_gb, Path(tmp), log)
        profile = [lb for lb in args.profile.split(",") if lb]
        rows = (
            {} if args.memory_options else run_inference(labels, args.device, assets, repeats, log, profile)
        )
    train_json = {" ".join([k[0], k[1], *k[2]]): v for k, v in train.items()}
    if args.memory_options:
        peak = (
            "peak RSS of the process (build included)"
            if args.device == "cpu"
            else "torch.cuda.max_memory_allocated"
        )
        print(
            f"\nTraining memory options, {PAPER_DEFAULT} (paper defaults), batch {TRAIN_BATCH}, device "
            f"{args.device}, {info['cpu']}, torch {info['torch']}; median of {steps} step(s)"
            f"{' after 1 warm-up' if warmup else ''}, one subprocess per row; peak mem = {peak}"
        )
        print(memory_table(train))
        if args.json:
            args.json.write_text(json.dumps({"machine": info, "train": train_json}, indent=1, default=str))
        return
    gemm_end = gemm_gflops(args.device)
    gemm = {
        p: {
            "best": max(gemm_start[p]["best"], gemm_end[p]["best"]),
            "median": statistics.median([gemm_start[p]["median"], gemm_end[p]["median"]]),
        }
        for p in gemm_start
    }
    info["load_avg_end"] = os.getloadavg()
    print(
        f"\nSimVLA vs SmolVLA vs X-VLA — random weights, real sizes, 2 views × {IMAGE_SIZE} px, batch 1 "
        f"inference, device {args.device}"
    )
    print(
        f"machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} ({info['threads']} threads)"
        + (f", {info['gpu']}" if "gpu" in info else "")
        + f"; load avg start {info['load_avg_start'][0]:.1f}, end {info['load_avg_end'][0]:.1f}"
    )
    print(
        f"GEMM 2048³ ceiling (best of start/end): fp32 {gemm['fp32']['best']:.0f} GFLOP/s, "
        f"bf16 {gemm['bf16']['best']:.0f} GFLOP/s "
        f"(medians {gemm['fp32']['median']:.0f} / {gemm['bf16']['median']:.0f})"
    )
    print(
        f"chunk: median of {repeats} after 1 warm-up, rows interleaved; "
        f"training (batch {TRAIN_BATCH}): median of "
        f"{steps} step(s){' after 1 warm-up' if warmup else ', first step, no warm-up'}, "
        "one subprocess per row\n"
    )
    print(table(rows, train, gemm, labels))
    print(
        "\nGFLOP/chunk: SimVLA rows from the analytic model (simvla_flops in this file), "
        "* = the FLOP counter; "
        "'counted' = torch's FLOP counter with the math SDPA kernel (matmuls only)."
    )
    print(
        "per action = chunk / n_action_steps ("
        + ", ".join(
            dict.fromkeys(
                f"{lb.split()[0]} {rows[lb]['n_action_steps']} of {rows[lb]['chunk_size']}" for lb in labels
            )
        )
        + "); ×SmolVLA compares rows of the same precision."
    )
    print(
        "bf16: "
        + "; ".join(dict.fromkeys(f"{lb.split()[0]}: {rows[lb]['bf16_mode']}" for lb in labels))
        + ". Training bf16 = torch.autocast (as lerobot-train with --policy.dtype=bfloat16); "
        "X-VLA also casts its weights."
    )
    peak_mem = (
        "peak RSS of the training subprocess (model build included)"
        if args.device == "cpu"
        else "torch.cuda.max_memory_allocated"
    )
    print(
        f"peak mem: {peak_mem}"
        "; OOM = the subprocess crossed the memory cap shown "
        "(90 % of free memory at its start, at most --mem-cap-gb) "
        "and stopped itself."
    )
    for label in (lb for lb in labels if "profile" in rows[lb]):
        for precision, ops in rows[label]["profile"].items():
            print(f"\ntop ops of one chunk, {label} {precision} (torch.profiler, self CPU time):\n{ops}")
    if not_trained:
        print("training not run (—): " + "; ".join(f"{lb}: {why}" for lb, why in not_trained.items()))
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "machine": info,
                    "gemm_start": gemm_start,
                    "gemm_end": gemm_end,
                    "repeats": repeats,
                    "rows": rows,
                    "train": train_json,
                },
                indent=1,
                default=str,
            )
        )


if __name__ == "__main__":
    main()
