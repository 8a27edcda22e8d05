"""Speed / compute / memory benchmark: SimVLA against LeRobot's SmolVLA and X-VLA, at real size.

    python benchmarks/bench.py [--device cpu|cuda] [--repeats N] [--quick] [--json out.json]

Imports: run as a script (not -m), so benchmarks/ is on sys.path, as pytest's `pythonpath` puts it for tests.

Every model is built offline with random weights at its real size (weights do not change the
timings): SimVLA on SmolVLM-500M (Idefics3: SigLIP-B/16 + SmolLM2-360M) with the small and the
large action head, LeRobot's SmolVLA on SmolVLM2-500M (its default) and X-VLA on Florence-2-large
(the X-VLA checkpoints' backbone). All get the same observation: two 384 px camera views, an
8-d state and one instruction; each policy then does its own resizing and tokenising
(SmolVLA pads images to 512 px; SimVLA pads text to 50 tokens, X-VLA to 64).

Measured in one run, on one machine:
  * per-chunk latency of `predict_action_chunk` (median of N after a warm-up), each row and precision
    in its own process, so that no row's time depends on which rows ran before it (run on a quiet
    machine: the table prints the load average); per executed action = chunk / n_action_steps;
  * GFLOP per chunk: an analytic model for SimVLA (`simvla_flops`, flops.py) and, for every policy,
    torch's FLOP counter with the math SDPA kernel (so attention is counted; CPU's fused SDPA
    kernel is invisible to the counter); achieved GFLOP/s against a 2048^3 GEMM in the same run;
  * one training step at batch 8 (forward, backward, grad clip, the policy's optimizer preset),
    each policy in its own subprocess so the peak memory (RSS on CPU, max_memory_allocated on
    CUDA) of one does not leak into another.

bf16 rows: SimVLA uses its own switch (`inference_bf16`: weights cast once, at build); X-VLA its
`dtype="bfloat16"` (whole model cast); SmolVLA has no switch, so its VLM + expert are cast
(as `load_vlm_weights=True` does). Training is fp32 unless the row says bf16 (autocast, what
`lerobot-train` does with `--policy.dtype=bfloat16`).

This file parses the flags and dispatches; common.py holds the shared fixtures (rows, assets, policies,
observation, RSS watchdog), flops.py the FLOP model, inference.py and training.py the measurements,
report.py the tables; --fsdp runs fsdp_memory.py, --rollout rollout.py. None of them imports this file.
"""

import os
import sys

if __name__ == "__main__" and os.environ.get("OMP_WAIT_POLICY") != "PASSIVE":
    # A spinning OpenMP runtime stalls every op 10-20x on a shared 2-core machine. libgomp reads the
    # variable when torch loads it, so re-exec if something imported torch before this line.
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    if "torch" in sys.modules:
        os.execv(sys.executable, [sys.executable, __file__, *sys.argv[1:]])

import argparse  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import common  # noqa: E402
import fsdp_memory  # noqa: E402
import inference  # noqa: E402
import report  # noqa: E402
import rollout  # noqa: E402
import torch  # noqa: E402
import training  # noqa: E402
from common import BASELINES, CUDA_ONLY, MEMORY_OPTIONS, PAPER_DEFAULT, SIMVLA_VARIANTS, TRAIN_BATCH  # noqa: E402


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
        "--precisions",
        default="native",
        choices=["native", "fp32", "fp32,bf16"],  # the table's build facts come from the fp32 rows
        help="precisions of the inference, training and memory jobs; native (default): fp32, and bf16 where "
        "the device computes it natively (the rule of --policy.dtype=auto: a CPU without bf16 units "
        "emulates it, and its bf16 rows take hours)",
    )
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
    parser.add_argument(
        "--tiny",
        action="store_true",
        help="toy size of the GPU check's dry run (common.toy_vlms, common.toy_heads), with --skip-train",
    )
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device visible")
    if args.memory_options and args.skip_train:
        parser.error("--memory-options only trains: drop --skip-train")
    precisions, skipped = common.precisions_to_run(args.precisions, args.device)
    repeats = args.repeats or (1 if args.quick else 5)
    steps, warmup = args.train_steps or (1 if args.quick else 2), not args.quick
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
    not_trained.update({lb: "an inference path" for lb in labels if lb in CUDA_ONLY | common.ONNX_ROWS})
    if args.skip_train:
        jobs, not_trained = [], dict.fromkeys(labels, "--skip-train")
    elif args.quick:
        jobs = [("SimVLA-S", "fp32", ()), ("SmolVLA", "fp32", ())]
        not_trained = {lb: "--quick" for lb in labels if lb not in ("SimVLA-S", "SmolVLA")}
    else:
        jobs = [(lb, p, ()) for p in precisions for lb in labels if lb not in not_trained]
    if args.memory_options:
        combos = [
            c for k in range(len(MEMORY_OPTIONS) + 1) for c in itertools.combinations(MEMORY_OPTIONS, k)
        ]
        jobs = [(PAPER_DEFAULT, p, c) for p in precisions for c in combos]
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.0f}s] {msg}", file=sys.stderr, flush=True)

    info = common.machine_info(args.device)
    log(f"machine: {info}")
    if skipped:  # named with the GEMM rates that justify it, measured small (an emulated bf16 2048³ is slow)
        rates = inference.gemm_gflops(args.device, 256, ("fp32", "bf16"))
        fp32, bf16 = (rates[p]["best"] for p in ("fp32", "bf16"))
        skipped = f"{skipped}; GEMM 256³: fp32 {fp32:.1f} GFLOP/s, bf16 {bf16:.1f} GFLOP/s"
        info["skipped"] = skipped
        log(f"skipped: {skipped}")
    with tempfile.TemporaryDirectory(prefix="simvla_bench_") as tmp:
        tmp = Path(tmp)
        assets = common.build_assets(tmp)
        if args.tiny:
            common.toy_vlms(assets)
            common.toy_heads()
        if args.fsdp:
            results = fsdp_memory.run(
                assets, tmp, args.world_size, args.batch, args.checkpointing, args.mem_cap_gb, log
            )
            text = fsdp_memory.report(results, info, args.batch, args.world_size, args.checkpointing)
            measured = {"fsdp": results}
        elif args.rollout:
            results = rollout.run(assets, tmp, args.fps, args.duration, log)
            info["load_avg_end"] = os.getloadavg()
            text = rollout.report(results, info, args.fps, args.duration)
            measured = {"rollout": {" ".join(k): v for k, v in results.items()}}
        else:
            gemm_n = 256 if args.tiny else 2048  # a bf16 2048³ GEMM takes minutes on a CPU without bf16 units
            onnx_rows = any(lb in common.ONNX_ROWS for lb in labels)
            gemm_start = inference.gemm_gflops(args.device, gemm_n, precisions)
            gemm_start |= inference.ort_gemm_gflops(gemm_n) if onnx_rows else {}
            log(f"GEMM 2048³: {gemm_start}")
            train = training.run_training(jobs, args.device, assets, steps, warmup, args.mem_cap_gb, tmp, log)
            measured = {"train": {" ".join([k[0], k[1], *k[2]]): v for k, v in train.items()}}
            if args.memory_options:
                text = report.memory_report(train, info, args.device, steps, warmup)
            else:
                profile = [lb for lb in args.profile.split(",") if lb]
                rows = inference.run_inference(
                    labels, args.device, assets, repeats, log, profile, args.tiny, precisions
                )
                gemm_end = inference.gemm_gflops(args.device, gemm_n, precisions)
                gemm_end |= inference.ort_gemm_gflops(gemm_n) if onnx_rows else {}
                gemm = {"gemm_start": gemm_start, "gemm_end": gemm_end}
                info["load_avg_end"] = os.getloadavg()
                text = report.speed_report(
                    rows, train, gemm, labels, info, args.device, repeats, steps, warmup, not_trained
                )
                measured = gemm | {"repeats": repeats, "rows": rows} | measured
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"machine": info, **measured}, indent=1, default=str))


if __name__ == "__main__":
    main()
