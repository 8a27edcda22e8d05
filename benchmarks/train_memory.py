"""Training memory of the paper-default model: 2 steps at batch 8 in bf16, without and with gradient
checkpointing, the peak of each in its own process (`torch.cuda.max_memory_allocated` on CUDA, peak RSS on
a CPU). scripts/gpu_check.sh runs it; lerobot-train does not report the peak.

    python benchmarks/train_memory.py [--device cuda] [--steps 2] [--json out.json] [--tiny]

The step is training.py's `train_worker`: the policy from common.build_policy, the optimizer its config's
preset builds from `get_optim_params()` (what lerobot-train builds), bf16 autocast (lerobot-train's
`--policy.dtype=bfloat16`), forward, backward, grad clip, optimizer step. No warm-up step: the peak covers
every step from the first, the AdamW moments from the first `optimizer.step()` on.

`--tiny` is the GPU check's toy size (common.toy_vlms, common.toy_heads): a wiring check, not speed or memory.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import common
import report
import training


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--label", default=common.PAPER_DEFAULT, help="the SimVLA row trained")
    parser.add_argument("--tiny", action="store_true", help="toy size (toy_vlms, toy_heads): a wiring check")
    parser.add_argument("--mem-cap-gb", type=float, default=19.0, help="CPU: the RSS that counts as OOM")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    jobs = [(args.label, "bf16", ()), (args.label, "bf16", ("checkpointing",))]
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.0f}s] {msg}", file=sys.stderr, flush=True)

    info = common.machine_info(args.device)
    with tempfile.TemporaryDirectory(prefix="simvla_train_memory_") as tmp:
        assets = common.build_assets(Path(tmp))
        if args.tiny:
            common.toy_vlms(assets)
        train = training.run_training(
            jobs, args.device, assets, args.steps, False, args.mem_cap_gb, Path(tmp), log, tiny=args.tiny
        )
    print(report.memory_report(train, info, args.device, args.steps, False))
    if args.tiny:
        print("(toy size: tiny VLM and head, a wiring check; the figures mean nothing)")
    if args.json:
        rows = {" ".join([k[0], k[1], *k[2]]): v for k, v in train.items()}
        args.json.write_text(json.dumps({"machine": info, "tiny": args.tiny, "train": rows}, indent=1))
    return 0 if all(r["status"] == "ok" for r in train.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
