"""Training memory of the paper-default model per process, sharded with FSDP, on CPU processes.

    python benchmarks/bench.py --fsdp [--world-size 2] [--batch 8] [--checkpointing]

The paper's Table 1 gives 9.3 GB peak training VRAM at batch 8, below the 12.2 GB that the fp32 weights,
gradients and AdamW moments of the 764 M-parameter default take in one process. Sharding that state over
N processes (FSDP FULL_SHARD, as examples/fsdp_simvla.yaml does on GPUs) divides it by N. This measures it:
torch FSDP v1 directly (accelerate does not enable FSDP on a CPU), gloo, the wrap units of
examples/fsdp_simvla.yaml, bf16 autocast, the policy's AdamW preset and its two param groups, one warm-up
step and one measured step. Each rank reports the bytes of its own shard of the weights, gradients and
AdamW moments (counted from the tensors) and its peak RSS.
"""

import functools
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import common
import torch

STATE_BYTES = {"weights": 4, "grads": 4, "adam_moments": 8}  # fp32 weights, grads, exp_avg + exp_avg_sq


def worker(spec: dict) -> None:
    """One rank: build, shard, two training steps, write this rank's measurements to spec["out"]."""
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP  # noqa: N817 (its usual name)
    from torch.distributed.fsdp.wrap import transformer_auto_wrap_policy
    from transformers.models.idefics3.modeling_idefics3 import Idefics3EncoderLayer
    from transformers.models.llama.modeling_llama import LlamaDecoderLayer

    from lerobot_policy_simvla.action_head import Block

    rank, world = spec["rank"], spec["world_size"]
    res = {"rank": rank, "world_size": world, "phase": "build"}
    out = Path(spec["out"])
    common.watch_rss(spec["mem_cap_gb"], res, out)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    options = ("checkpointing",) if spec["checkpointing"] else ()
    assets = {k: Path(v) for k, v in spec["assets"].items()}
    policy, pre = common.build_policy(common.PAPER_DEFAULT, "cpu", assets, options)
    res["params_total"] = sum(p.numel() for p in policy.parameters())
    res["rss_after_build_gb"] = common.rss_gb()
    policy.train()
    model = policy
    if world > 1:
        units = {Block, LlamaDecoderLayer, Idefics3EncoderLayer}
        wrap = functools.partial(transformer_auto_wrap_policy, transformer_layer_cls=units)
        model = FSDP(policy, auto_wrap_policy=wrap, use_orig_params=True, device_id=torch.device("cpu"))
        res["fsdp_units"] = len(FSDP.fsdp_modules(model))
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    batch = pre(common.raw_observation(spec["batch"], chunk=policy.config.chunk_size, seed=rank))

    def step():
        optimizer.zero_grad(set_to_none=False)
        res["phase"] = "forward"
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss, _ = model(dict(batch))
        res["phase"] = "backward"
        loss.backward()
        res["phase"] = "optimizer"
        if world > 1:
            model.clip_grad_norm_(preset.grad_clip_norm)
        else:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
        return float(loss)

    step()
    t = time.perf_counter()
    res["loss"] = step()
    res["step_s"] = time.perf_counter() - t
    moments = [s for st in optimizer.state.values() for k, s in st.items() if k in ("exp_avg", "exp_avg_sq")]
    local = sum(s.numel() for s in moments) // 2  # one exp_avg per trained element of this rank's shard
    res["local_params"] = local
    res["state_gb"] = {k: local * b / 2**30 for k, b in STATE_BYTES.items()}
    res["peak_gb"] = common.peak_rss_gb()
    res.update(status="ok", phase="done")
    out.write_text(json.dumps(res))
    torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(
    assets, workdir: Path, world_size: int, batch: int, checkpointing: bool, mem_cap_gb: float, log
) -> dict:
    """The same step at world size 1 (no sharding) and `world_size` (FSDP), one process per rank."""
    results = {}
    for world in (1, world_size):
        port, procs, outs = _free_port(), [], []
        for rank in range(world):
            outs.append(workdir / f"fsdp_w{world}_r{rank}.json")
            spec = dict(
                rank=rank,
                world_size=world,
                batch=batch,
                checkpointing=checkpointing,
                mem_cap_gb=mem_cap_gb / world,
                out=str(outs[-1]),
                assets={k: str(v) for k, v in assets.items()},
            )
            env = {
                **os.environ,
                "MASTER_ADDR": "127.0.0.1",
                "MASTER_PORT": str(port),
                "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // world)),
            }
            cmd = [sys.executable, __file__, json.dumps(spec)]
            procs.append(
                subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            )
        logs = [p.communicate()[1] for p in procs]
        ranks = []
        for out, proc, err in zip(outs, procs, logs, strict=True):
            ranks.append(
                json.loads(out.read_text())
                if out.is_file()
                else {"status": f"exit {proc.returncode}", "detail": err[-800:]}
            )
        results[world] = ranks
        log(
            f"FSDP world {world}: "
            + "; ".join(
                json.dumps({k: r.get(k) for k in ("status", "state_gb", "peak_gb", "detail")}) for r in ranks
            )
        )
    return results


def report(results: dict, info: dict, batch: int, world_size: int, checkpointing: bool) -> str:
    lines = [
        f"\n{common.PAPER_DEFAULT} training step, batch {batch} per process, bf16 autocast, AdamW preset"
        f"{', gradient checkpointing' if checkpointing else ''}; 1 process, then {world_size} "
        f"under FSDP FULL_SHARD (gloo); {info['cpu']}, torch {info['torch']}\n",
        "| processes | rank | weights shard GiB | grads GiB | AdamW moments GiB | state GiB | peak RSS GiB "
        "| RSS after build GiB | step s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for world, ranks in results.items():
        for r in ranks:
            if r.get("status") != "ok":
                why = f"{r.get('status')} {r.get('detail', '')[:80]}"
                lines.append(f"| {world} | {r.get('rank', '?')} | {why} | | | | | | |")
                continue
            s = r["state_gb"]
            lines.append(
                f"| {world} | {r['rank']} | {s['weights']:.2f} | {s['grads']:.2f} | "
                f"{s['adam_moments']:.2f} | {sum(s.values()):.2f} | {r['peak_gb']:.1f} | "
                f"{r['rss_after_build_gb']:.2f} | {r['step_s']:.1f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    worker(json.loads(sys.argv[1]))
