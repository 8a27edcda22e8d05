"""Training rows: steps at batch 8 (forward, backward, grad clip, the policy's optimizer preset), each row
in its own process (`python training.py SPEC`), so that the peak memory of one does not leak into another."""

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import common
import torch


def _available_gb() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    return float("inf")


def train_worker(spec: dict) -> None:
    """Runs in its own process: build, one warm-up step, `steps` timed steps; peak memory of this process."""
    device, out_path = spec["device"], Path(spec["out"])
    res = {k: spec[k] for k in ("label", "precision", "options")} | {"phase": "build"}
    if device == "cpu":
        res["mem_cap_gb"] = min(spec["mem_cap_gb"], 0.9 * (_available_gb() + common.rss_gb()))
        common.watch_rss(res["mem_cap_gb"], res, out_path)
    torch.manual_seed(0)
    assets = {k: Path(v) for k, v in spec["assets"].items()}
    # bf16 training is autocast; X-VLA also casts its whole model (its own bf16)
    xvla_bf16 = spec["precision"] == "bf16" and spec["label"] == "X-VLA"
    policy, pre = common.build_policy(spec["label"], device, assets, spec["options"], bf16=xvla_bf16)
    if xvla_bf16:
        res["bf16_mode"] = common.BF16_MODE["X-VLA"]
    res["rss_after_build_gb"] = common.rss_gb() if device == "cpu" else None
    cfg = policy.config
    batch = pre(common.raw_observation(common.TRAIN_BATCH, chunk=cfg.chunk_size))
    preset = cfg.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    params = [p for g in optimizer.param_groups for p in g["params"]]
    autocast = torch.autocast(
        torch.device(device).type, dtype=torch.bfloat16, enabled=spec["precision"] == "bf16"
    )
    policy.train()

    def step():
        common.sync(device)
        t = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        res["phase"] = "forward"
        with autocast:
            loss, _ = policy.forward(dict(batch))
        res["phase"] = "backward"
        loss.backward()
        res["phase"] = "optimizer"
        common.sync(device)
        t_opt = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, preset.grad_clip_norm)
        optimizer.step()
        common.sync(device)
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite loss {loss}")
        return time.perf_counter() - t, time.perf_counter() - t_opt

    res["warmup_s"] = step()[0] if spec["warmup"] else None
    res["steps_s"], res["optimizer_s"] = map(list, zip(*(step() for _ in range(spec["steps"])), strict=True))
    res["step_median_s"] = statistics.median(res["steps_s"])
    res["optimizer_median_s"] = statistics.median(res["optimizer_s"])
    if device == "cpu":
        res["peak_gb"], res["peak_kind"] = common.peak_rss_gb(), "peak RSS of the process (build included)"
    else:
        res["peak_gb"] = torch.cuda.max_memory_allocated() / 2**30
        res["peak_kind"] = "torch.cuda.max_memory_allocated"
    res.update(status="ok", phase="done", params_trainable=sum(p.numel() for p in params))
    out_path.write_text(json.dumps(res))


def run_training(jobs, device, assets, steps, warmup, mem_cap_gb, workdir: Path, log, tiny=False) -> dict:
    """jobs: (label, precision, options) tuples, also the keys of the result. Each job in its own process;
    `tiny`: with the GPU check's toy heads (common.toy_heads)."""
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
            tiny=tiny,
        )
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, json.dumps(spec)], capture_output=True, text=True)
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


if __name__ == "__main__":
    worker_spec = json.loads(sys.argv[1])
    if worker_spec.get("tiny"):
        common.toy_heads()
    train_worker(worker_spec)
