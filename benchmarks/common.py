"""Shared fixtures of the benchmarks: the rows, the offline assets, each policy built at real size with random
weights, the observation they all get, their bf16 switches, the RSS watchdog of the worker processes, the
machine line. Imports no other module of benchmarks/."""

import contextlib
import json
import os
import platform
import resource
import threading
import time
from pathlib import Path

import torch

from lerobot_policy_simvla.precision import probe_hardware

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

TASK = "put the black bowl on the plate"
CAMERAS = ("observation.images.image", "observation.images.image2")
IMAGE_SIZE, STATE_DIM, ACTION_DIM, TRAIN_BATCH = 384, 8, 7, 8

# The SimVLA rows: label → config overrides. SmolVLA and X-VLA (BASELINES) use their LeRobot defaults.
SIMVLA_VARIANTS = {
    "SimVLA-S": dict(head_size="small"),
    "SimVLA-S prefix-cache": dict(head_size="small", prefix_cache=True),
    "SimVLA-L": dict(head_size="large"),
    "SimVLA-L prefix-cache": dict(head_size="large", prefix_cache=True),
    "SimVLA-S compiled": dict(head_size="small", compile_model=True),  # VLM encode + velocity, inductor
    "SimVLA-L compiled": dict(head_size="large", compile_model=True),
    "SimVLA-S cuda-graph": dict(head_size="small", cuda_graph=True),  # --device cuda only
    "SimVLA-L cuda-graph": dict(head_size="large", cuda_graph=True),
    # SimVLA 2.0 at the paper size: SigLIP2-L/16 at 256 px (256 tokens a view), no LM, the large head
    "SimVLA2-L": dict(head_size="large", type="simvla2"),
    # simvla-export's graphs in ONNX Runtime (fp32; int8: the velocity graph quantised), exported by the row
    "SimVLA-S onnx": dict(head_size="small", runtime="onnxruntime"),
    "SimVLA-S onnx int8": dict(head_size="small", runtime="onnxruntime"),
    "SimVLA-L onnx": dict(head_size="large", runtime="onnxruntime"),
    "SimVLA-L onnx int8": dict(head_size="large", runtime="onnxruntime"),
}
CUDA_ONLY = {lb for lb, overrides in SIMVLA_VARIANTS.items() if overrides.get("cuda_graph")}
ONNX_ROWS = {lb for lb, overrides in SIMVLA_VARIANTS.items() if overrides.get("runtime") == "onnxruntime"}
# A graph replay, compiled kernels or ONNX Runtime dispatch no aten ops for the FLOP counter: the model's.
COMPILED = {lb for lb, overrides in SIMVLA_VARIANTS.items() if overrides.get("compile_model")}
NOT_COUNTED = CUDA_ONLY | ONNX_ROWS | COMPILED
BASELINES = ("SmolVLA", "X-VLA")
# Training-memory options (`--memory-options`), each a set of SimVLA config overrides; same math.
MEMORY_OPTIONS = {
    "checkpointing": dict(gradient_checkpointing=True),
    "fused AdamW": dict(optimizer_fused=True),
}
PAPER_DEFAULT = "SimVLA-L"  # the config's defaults: large head (T6)
# Each family's bf16 inference mode (`build_policy(bf16=True)`); SmolVLA has no switch.
BF16_MODE = {
    "SimVLA": "weights cast to bf16 once, at build (inference_bf16)",
    "SmolVLA": "VLM + expert cast to bf16",
    "X-VLA": "weights cast (dtype=bfloat16)",
}


def build_assets(root: Path) -> dict[str, Path]:
    from transformers import SmolVLMConfig

    from lerobot_policy_simvla.tools import offline_vlm as ov

    smol_tok = ov.smolvlm2_tokenizer()
    dirs = {
        "simvla_vlm": root / "smolvlm_500m",
        "smolvla_vlm": root / "smolvlm2_500m",
        "xvla_tok": root / "bart_tok",
        "simvla2_vision": root / "siglip2_large",
        "simvla2_tokenizer": root / "bert_uncased_wordpiece",
    }
    # SimVLA 2.0's tower (google/siglip2-large-patch16-256) and a tokenizer of bert-base-uncased's size
    ov.siglip2_large_vision_dir(dirs["simvla2_vision"])
    ov.build_wordpiece_tokenizer(dirs["simvla2_tokenizer"], vocab_size=ov.BERT_UNCASED_VOCAB)
    # SimVLA's default backbone, SmolVLM-500M-Instruct (Idefics3).
    ov.smolvlm_500m_config().save_pretrained(dirs["simvla_vlm"])
    smol_tok.save_pretrained(dirs["simvla_vlm"])
    # SmolVLA's default backbone, SmolVLM2-500M-Video-Instruct: the same architecture as model_type smolvlm.
    # SmolVLA reads config + processor from vlm_model_name even with load_vlm_weights=False.
    ov.smolvlm_500m_config(
        SmolVLMConfig, image_token_id=smol_tok.convert_tokens_to_ids("<image>")
    ).save_pretrained(dirs["smolvla_vlm"])
    ov.smolvlm2_processor(smol_tok, 512, image_seq_len=64).save_pretrained(dirs["smolvla_vlm"])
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
    ones, zeros = torch.ones, torch.zeros
    lows, highs = ("min", "q01", "q10"), ("max", "q99", "q90")

    def vec(d):
        return {"mean": zeros(d), "std": ones(d)} | {k: -ones(d) for k in lows} | {k: ones(d) for k in highs}

    stats = {"observation.state": vec(STATE_DIM), "action": vec(ACTION_DIM)}
    for k in CAMERAS:
        stats[k] = {
            "mean": torch.full((3, 1, 1), 0.5),
            "std": torch.full((3, 1, 1), 0.25),
            "min": zeros(3, 1, 1),
            "max": ones(3, 1, 1),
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
        obs["action"] = torch.rand(batch, chunk, ACTION_DIM, generator=g)  # in [0, 1], as X-VLA's BCE wants
        obs["action_is_pad"] = torch.zeros(batch, chunk, dtype=torch.bool)
    return obs


def build_policy(label: str, device: str, assets: dict[str, Path], options=(), bf16: bool = False):
    """(policy, preprocessor) for a row label, random weights, in eval mode on `device`; `options` are
    MEMORY_OPTIONS names (SimVLA only); `bf16`: the policy's own bf16 mode (BF16_MODE)."""
    from lerobot.policies.factory import make_pre_post_processors

    inputs, outputs = _features()
    kw = dict(device=device, input_features=inputs, output_features=outputs)
    if label in SIMVLA_VARIANTS:
        from lerobot_policy_simvla import SimVLA2Config, SimVLA2Policy, SimVLAConfig, SimVLAPolicy

        overrides = {k: v for name in options for k, v in MEMORY_OPTIONS[name].items()}
        row = dict(SIMVLA_VARIANTS[label])
        if row.pop("type", "simvla") == "simvla2":
            config_class, policy_class = SimVLA2Config, SimVLA2Policy
            sources = dict(
                vlm_model_name=str(assets["simvla2_vision"]), tokenizer_name=str(assets["simvla2_tokenizer"])
            )
        else:
            config_class, policy_class = SimVLAConfig, SimVLAPolicy
            sources = dict(vlm_model_name=str(assets["simvla_vlm"]))
        cfg = config_class(
            **sources,
            load_vlm_weights=False,
            **kw,
            **row,
            **overrides,
            inference_bf16=bf16,
            dtype="float32",  # each row sets its precision from outside (autocast, inference_bf16)
        )
        policy = policy_class(cfg)
        if label in ONNX_ROWS:
            policy = exported_policy(policy, "int8" in label)
    elif label == "SmolVLA":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        cfg = SmolVLAConfig(vlm_model_name=str(assets["smolvla_vlm"]), load_vlm_weights=False, **kw)
        policy = SmolVLAPolicy(cfg)
        if bf16:
            policy.model.vlm_with_expert.to(torch.bfloat16)
    elif label == "X-VLA":
        from lerobot.policies.xvla.configuration_xvla import XVLAConfig
        from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

        from lerobot_policy_simvla.tools.offline_vlm import florence2_config

        cfg = XVLAConfig(
            florence_config=florence2_config("large").to_dict(),
            tokenizer_name=str(assets["xvla_tok"]),
            dtype="bfloat16" if bf16 else "float32",
            **kw,
        )
        policy = XVLAPolicy(cfg)
    else:
        raise ValueError(label)
    policy.to(device).eval()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=_dummy_stats())
    return policy, pre


def exported_policy(policy, int8: bool):
    """`policy` (runtime='onnxruntime') saved, exported by simvla-export (`int8`: its velocity graph
    quantised) and loaded back, as a user deploys it; the checkpoint lives in a temporary directory."""
    import tempfile

    from lerobot_policy_simvla.tools.export_onnx import export

    checkpoint = Path(tempfile.mkdtemp(prefix="simvla_onnx_")) / "pretrained_model"
    policy.save_pretrained(checkpoint)
    export(str(checkpoint), int8=int8)
    return type(policy).from_pretrained(checkpoint, config=policy.config)


def n_params(module, trainable_only=False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def rss_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def watch_rss(cap_gb: float, res: dict, out: Path) -> None:
    """A worker process stops itself (exit 3, `res` written to `out` as OOM) once its RSS passes `cap_gb`,
    rather than let the kernel's OOM killer pick a neighbour's process. `res["phase"]` says where it was."""

    def watch():
        while rss_gb() <= cap_gb:
            time.sleep(0.05)
        detail = f"RSS > {cap_gb:.1f} GB cap during {res['phase']}"
        out.write_text(json.dumps(res | {"status": "OOM", "detail": detail}))
        os._exit(3)

    threading.Thread(target=watch, daemon=True).start()


def precisions_to_run(asked: str, device: str) -> tuple[list[str], str | None]:
    """The precisions of every job, and what was skipped and why: "native" is fp32, plus bf16 where the
    device computes it natively (precision.py's rule, as --policy.dtype=auto)."""
    if asked != "native":
        return asked.split(","), None
    native, why = probe_hardware(device).native_bf16()
    if native:
        return ["fp32", "bf16"], None
    return ["fp32"], f"bf16 rows ({probe_hardware(device)}: {why}; --precisions fp32,bf16 runs them anyway)"


def machine_info(device) -> dict:
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor(),
        "cores": os.cpu_count(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_avg_start": os.getloadavg(),
    }
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        info["cpu"] = next(
            (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), info["cpu"]
        )
    with contextlib.suppress(OSError):
        info["mem_total_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name()
    info["bf16_native"] = probe_hardware(device).native_bf16()  # (bool, the capability that says so)
    return info


# The GPU check's toy size (`--tiny` of bench.py, train_memory.py, cuda_syncs.py): tiny VLM configs at the
# real image sizes and tokens per view, and tiny heads: every row runs the real code in seconds on a CPU.
def toy_vlms(assets: dict[str, Path]) -> None:
    """Overwrite the real-size VLM configs that `build_assets` wrote with tiny ones of the same classes, on
    the real grids: both towers are 512 px of 16 px patches, as the real ones (transformers' Idefics3 position
    buckets come from the tower's size: a 384 px tower, 24 a side, gets one float-rounded bucket more in torch
    than in ONNX, and its export fails); SimVLA's 384 px views give 36 tokens, SmolVLA's 512 px views 64."""
    from transformers import Idefics3Config, SiglipVisionConfig, SmolVLMConfig

    from lerobot_policy_simvla.tools import offline_vlm as ov

    tok = ov.smolvlm2_tokenizer()
    vocab, image_token = ov._round_vocab(len(tok)), tok.convert_tokens_to_ids("<image>")
    for key, config_class in (("simvla_vlm", Idefics3Config), ("smolvla_vlm", SmolVLMConfig)):
        cfg = ov.tiny_smolvlm_config(vocab, image_token, image_size=512, config_class=config_class)
        cfg.vision_config.patch_size, cfg.scale_factor = 16, 4
        cfg.save_pretrained(assets[key])
    # SimVLA 2.0's tower, tiny, on the real grid (256 px / 16 = 256 tokens a view)
    toy = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2)
    SiglipVisionConfig(**(ov.SIGLIP2_LARGE_VISION | toy)).save_pretrained(assets["simvla2_vision"])


def toy_heads() -> None:
    """Shrink the head of every SimVLA row (SIMVLA_VARIANTS) in this process; large stays larger."""
    for overrides in SIMVLA_VARIANTS.values():
        large = overrides["head_size"] == "large"
        overrides.update(head_hidden_size=64 if large else 32, head_depth=3 if large else 2, head_num_heads=4)
