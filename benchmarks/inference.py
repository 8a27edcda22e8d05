"""Inference rows: per-chunk latency of `predict_action_chunk` (median of N after a warm-up, each row in its
own process), the FLOP counter on the warm-up chunk, the 2048³ GEMM ceiling, torch.profiler's top ops."""

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import common
import torch
from flops import counted_flops, simvla_flops


def gemm_gflops(device: str, n: int = 2048, precisions=("fp32", "bf16")) -> dict[str, dict[str, float]]:
    out, reps = {}, 50 if device.startswith("cuda") else 5
    for name, dtype in [(p, {"fp32": torch.float32, "bf16": torch.bfloat16}[p]) for p in precisions]:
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


def ort_gemm_gflops(n: int = 2048) -> dict[str, dict[str, float]]:
    """ONNX Runtime's n³ GEMM with an n × n weight, in fp32 and as simvla-export --int8 quantises it (int8
    weights, the activation quantised per call): the ceilings of the onnx rows."""
    import tempfile

    import numpy as np
    import onnx
    import onnxruntime
    from onnx import TensorProto, helper, numpy_helper

    from lerobot_policy_simvla.tools.export_onnx import quantize_int8

    weight = numpy_helper.from_array(np.random.default_rng(0).standard_normal((n, n), np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "w"], ["y"])],
        "gemm",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])],
        [weight],
    )
    out, a = {}, np.random.default_rng(1).standard_normal((n, n), np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        fp32, int8 = Path(tmp) / "gemm.onnx", Path(tmp) / "gemm_int8.onnx"
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), fp32)
        quantize_int8(fp32, int8)
        for name, file in (("ort fp32", fp32), ("int8", int8)):
            session = onnxruntime.InferenceSession(str(file), providers=["CPUExecutionProvider"])
            session.run(None, {"a": a})
            times = []
            for _ in range(5):
                t = time.perf_counter()
                session.run(None, {"a": a})
                times.append(time.perf_counter() - t)
            best, median = min(times), statistics.median(times)
            out[name] = {"best": 2 * n**3 / best / 1e9, "median": 2 * n**3 / median / 1e9}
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


def run_inference(labels, device, assets, repeats, log, profile=(), tiny=False, precisions=("fp32", "bf16")):
    """One row per label: build facts, FLOP (model and counted), fp32 then bf16 chunk times, profiles. Each
    (row, precision) runs in a fresh process (`python inference.py SPEC`), so that no row's time depends on
    which other rows ran before it in the same process (allocator state, cached kernels, threads)."""
    rows = {label: {} for label in labels}
    for precision in precisions:  # each builds its own policy: SimVLA's bf16 is a build-time switch
        for label in [lb for lb in labels if precision == "fp32" or lb not in common.ONNX_ROWS]:
            spec = dict(label=label, precision=precision, device=device, repeats=repeats, tiny=tiny)
            spec |= dict(profile=label in profile, assets={k: str(v) for k, v in assets.items()})
            proc = subprocess.run(
                [sys.executable, __file__, json.dumps(spec)], capture_output=True, text=True
            )
            if proc.returncode:
                raise RuntimeError(f"{label} {precision}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
            row = json.loads(proc.stdout.splitlines()[-1])
            if profiled := row.pop("profile", None):
                rows[label].setdefault("profile", {}).update(profiled)
            rows[label] |= row
            times = ", ".join(f"{t:.2f}s" for t in row[precision]["all_s"])
            log(f"{label} {precision}: chunks {times}")
    return rows


def _chunk(policy, batch):
    policy.reset()
    with torch.no_grad():
        return policy.predict_action_chunk(dict(batch))


def inference_worker(spec: dict) -> dict:
    """Runs in its own process: build one policy, a warm-up chunk (fp32: under the FLOP counter), then
    `repeats` timed chunks, and a profile if asked."""
    label, precision, device = spec["label"], spec["precision"], spec["device"]
    assets = {k: Path(v) for k, v in spec["assets"].items()}
    t = time.perf_counter()
    policy, pre = common.build_policy(label, device, assets, bf16=precision == "bf16")
    batch = pre(common.raw_observation(1))
    row, cfg = {}, policy.config
    if precision == "fp32":
        row |= {
            "params_total": common.n_params(policy),
            "params_trainable": common.n_params(policy, trainable_only=True),
            "chunk_size": cfg.chunk_size,
            "n_action_steps": cfg.n_action_steps,
            "build_s": time.perf_counter() - t,
        }
        if label in common.SIMVLA_VARIANTS and cfg.type == "simvla":  # the model is SmolVLM's; 2.0: counted
            row["flop_model"] = simvla_flops(cfg, policy.vlm_config, len(common.CAMERAS))
    else:
        row["bf16_mode"] = common.BF16_MODE["SimVLA" if label in common.SIMVLA_VARIANTS else label]
    if precision == "fp32" and label not in common.NOT_COUNTED:
        row["flop_counted"], out = counted_flops(lambda: _chunk(policy, batch))
    else:
        out = _chunk(policy, batch)
    if not torch.isfinite(out.float()).all():
        raise RuntimeError(f"{label} {precision}: non-finite actions")
    row["action_shape"] = tuple(out.shape)
    times = []
    for _ in range(spec["repeats"]):
        common.sync(device)
        start = time.perf_counter()
        _chunk(policy, batch)
        common.sync(device)
        times.append(time.perf_counter() - start)
    row[precision] = {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "all_s": times,
    }
    if spec["profile"]:
        row["profile"] = {precision: top_ops(lambda: _chunk(policy, batch))}
    return row


if __name__ == "__main__":
    worker_spec = json.loads(sys.argv[1])
    if worker_spec["tiny"]:
        common.toy_heads()
    print(json.dumps(inference_worker(worker_spec)))
