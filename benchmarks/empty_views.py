"""The chunk time with an empty camera slot, before and after empty slots skip the vision tower (issue 48).

    python benchmarks/empty_views.py [--row SimVLA-S] [--reps 5] [--out outputs/empty_views.json]

Two cameras and `empty_cameras=1` (three view slots, one empty), at real size with random weights, in fp32
(or bf16 autocast with --bf16). "before" encodes the empty slot as a black view and masks it out, which is
what the model computed before it skipped empty slots (tests/test_deployment.py asserts the two give the
same actions bit for bit); "after" is the model as it is. Both run in this one process, alternating, from
the same inputs and noise; the table gives the median chunk time of each and their ratio.
"""

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import common
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--row", default="SimVLA-S", choices=sorted(common.SIMVLA_VARIANTS))
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (where bf16 is native)")
    parser.add_argument("--out", type=Path, default=Path("outputs/empty_views.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    common.SIMVLA_VARIANTS[args.row] = {**common.SIMVLA_VARIANTS[args.row], "empty_cameras": 1}
    assets = common.build_assets(Path(tempfile.mkdtemp()))
    policy, pre = common.build_policy(args.row, "cpu", assets)
    inputs = policy.prepare_inputs(pre(common.raw_observation(1)))
    black = tuple(torch.zeros_like(inputs.views[0]) if v is None else v for v in inputs.views)
    paths = {"before (empty slot encoded, masked)": dataclasses.replace(inputs, views=black), "after": inputs}
    noise = torch.randn(1, policy.config.chunk_size, policy.config.action_dim)
    times = {name: [] for name in paths}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
        for _ in range(args.reps + 1):  # the first round warms up
            for name, given in paths.items():
                start = time.perf_counter()
                policy.model.sample_actions(given, noise)
                times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(t[1:]) for name, t in times.items()}
    machine = common.machine_info("cpu")
    print(f"{args.row}, 2 cameras + 1 empty slot, batch 1, {'bf16' if args.bf16 else 'fp32'}, {machine}")
    print("| path | chunk s | × before |\n|---|---|---|")
    before = next(iter(medians.values()))
    for name, median in medians.items():
        print(f"| {name} | {median:.2f} | {median / before:.2f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"row": args.row, "machine": machine, "seconds": times}, indent=1))


if __name__ == "__main__":
    main()
