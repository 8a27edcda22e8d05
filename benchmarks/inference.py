"""Inference rows: per-chunk latency of `predict_action_chunk` (median of N after a warm-up, rows
interleaved), the FLOP counter on the warm-up chunk, the 2048³ GEMM ceiling, torch.profiler's top ops."""

import gc
import statistics
import time

import common
import torch
from flops import counted_flops, simvla_flops


def gemm_gflops(device: str, n: int = 2048) -> dict[str, dict[str, float]]:
    out, reps = {}, 50 if device.startswith("cuda") else 5
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
        a @ b
        times = []
        for _ in range(reps):
            common.sync(device)
            t = time.perf_counter()
            a @ b
            common.sync(device)
            times.append(time.perf_counter() - t)
        out[name] = {"best": 2 * n**3 / min(times) / 1e9, "median": 2 * n**3 / statistics.median(times) / 1e9}
    return out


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
    """One row per label: build facts, FLOP (model and counted), fp32 then bf16 chunk times, profiles."""
    rows = {label: {} for label in labels}
    for precision in ("fp32", "bf16"):  # each builds its own policies: SimVLA's bf16 is a build-time switch
        _run_precision(precision, rows, device, assets, repeats, log, profile)
        gc.collect()
    return rows


def _chunk(policy, batch):
    policy.reset()
    with torch.no_grad():
        return policy.predict_action_chunk(dict(batch))


def _run_precision(precision, rows, device, assets, repeats, log, profile) -> None:
    raw, policies = common.raw_observation(1), {}
    simvla_vlm = None  # one VLM for every SimVLA row: random weights do not change the timings
    for label, row in rows.items():
        t = time.perf_counter()
        policy, pre = common.build_policy(label, device, assets, bf16=precision == "bf16")
        if label in common.SIMVLA_VARIANTS:
            if simvla_vlm is None:
                simvla_vlm = policy.model.vlm
            policy.model.vlm = simvla_vlm
            gc.collect()
        policies[label] = (
            policy,
            pre({k: v.clone() if torch.is_tensor(v) else list(v) for k, v in raw.items()}),
        )
        build_s, cfg = time.perf_counter() - t, policy.config
        if precision == "fp32":
            row |= {
                "params_total": common.n_params(policy),
                "params_trainable": common.n_params(policy, trainable_only=True),
                "chunk_size": cfg.chunk_size,
                "n_action_steps": cfg.n_action_steps,
                "build_s": build_s,
            }
            if label in common.SIMVLA_VARIANTS:
                row["flop_model"] = simvla_flops(cfg, policy.vlm_config, len(common.CAMERAS))
        else:
            row["bf16_mode"] = common.BF16_MODE["SimVLA" if label in common.SIMVLA_VARIANTS else label]
        log(f"built {label} {precision}: {row['params_total'] / 1e6:.1f} M params in {build_s:.0f} s")

    for label, (policy, batch) in policies.items():  # warm-up (fp32: under the FLOP counter)
        if precision == "fp32" and label not in common.NOT_COUNTED:
            rows[label]["flop_counted"], out = counted_flops(lambda p=policy, b=batch: _chunk(p, b))
        else:
            out = _chunk(policy, batch)
        if not torch.isfinite(out.float()).all():
            raise RuntimeError(f"{label} {precision}: non-finite actions")
        rows[label]["action_shape"] = tuple(out.shape)
    times = {label: [] for label in policies}
    for r in range(repeats):  # interleaved: one chunk of every row per round
        for label, (policy, batch) in policies.items():
            common.sync(device)
            t = time.perf_counter()
            _chunk(policy, batch)
            common.sync(device)
            times[label].append(time.perf_counter() - t)
        log(
            f"{precision} round {r + 1}/{repeats}: "
            + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items())
        )
    for label, ts in times.items():
        rows[label][precision] = {
            "median_s": statistics.median(ts),
            "min_s": min(ts),
            "max_s": max(ts),
            "all_s": ts,
        }
    for label in (lb for lb in profile if lb in policies):
        rows[label].setdefault("profile", {})[precision] = top_ops(lambda p=policies[label]: _chunk(*p))
