"""Every host synchronisation of the predict path's second chunk on CUDA, with where it comes from.

    python benchmarks/cuda_syncs.py [--device cuda] [--label SimVLA-L] [--json out.json] [--tiny]

The policy (random weights, real size unless --tiny) gets one observation through its preprocessor, as a
robot's rollout does: `select_action` fills the queue (the first chunk: tokenizer cache, lazy buffers), then,
under `torch.cuda.set_sync_debug_mode("warn")`, `select_action` runs again until the second chunk is
predicted and its queue is used. Every warning torch raises for a synchronising call is listed with the first
frame of its stack inside this package (or else LeRobot, or else transformers), the innermost frame and the
count. On a CPU there is no sync debug mode: the same chunks run and nothing is listed (the dry run).
"""

import argparse
import collections
import json
import sys
import tempfile
import traceback
import warnings
from pathlib import Path

import common
import torch

import lerobot_policy_simvla

SKIP = ("/warnings.py",)  # the warning machinery's own frames


def _owner_dirs() -> dict[str, str]:
    """The folders whose frames name a sync's origin, in this order of preference."""
    import lerobot
    import transformers

    modules = (lerobot_policy_simvla, lerobot, transformers)
    return {m.__name__: str(Path(m.__file__).parent) + "/" for m in modules}


def _site(frame: traceback.FrameSummary) -> str:
    return f"{frame.filename}:{frame.lineno} ({frame.name}): {(frame.line or '').strip()}"


def record_syncs(fn) -> list[dict]:
    """Run `fn` and return the sync warnings it raised, each with its origin and innermost frame."""
    owners, seen = _owner_dirs(), []

    def show(message, category, filename, lineno, file=None, line=None):
        if "synchroniz" not in str(message):
            return
        stack = [f for f in traceback.extract_stack()[:-1] if not f.filename.endswith(SKIP)]
        origin = next(
            (
                f"{name}: {_site(f)}"
                for name, d in owners.items()
                for f in reversed(stack)
                if f.filename.startswith(d)
            ),
            "outside the package, LeRobot and transformers",
        )
        seen.append(
            {"warning": str(message).splitlines()[0], "origin": origin, "innermost": _site(stack[-1])}
        )

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        fn()
    counts = collections.Counter((s["warning"], s["origin"], s["innermost"]) for s in seen)
    return [dict(warning=w, origin=o, innermost=i, count=n) for (w, o, i), n in counts.items()]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument(
        "--label", default=common.PAPER_DEFAULT, help="a SimVLA row of common.SIMVLA_VARIANTS"
    )
    parser.add_argument(
        "--tiny", action="store_true", help="toy size (common.toy_vlms, common.toy_heads): a wiring check"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device visible")
    with tempfile.TemporaryDirectory(prefix="simvla_syncs_") as tmp:
        assets = common.build_assets(Path(tmp))
        if args.tiny:
            common.toy_vlms(assets)
            common.toy_heads()
        policy, pre = common.build_policy(args.label, args.device, assets)
    batch = pre(common.raw_observation(1))
    steps = policy.config.n_action_steps

    def chunk():
        with torch.no_grad():
            for _ in range(steps):
                action = policy.select_action(dict(batch))
        return action

    chunk()  # the first chunk of the episode
    if args.device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("warn")
        try:
            syncs = record_syncs(chunk)
        finally:
            torch.cuda.set_sync_debug_mode(0)
        note = f"second chunk ({steps} select_action calls) under set_sync_debug_mode('warn')"
    else:
        chunk()
        syncs, note = [], "no CUDA: the two chunks ran on the CPU, where there is no sync debug mode"
    total = sum(s["count"] for s in syncs)
    print(f"{args.label}{' (toy size)' if args.tiny else ''} on {args.device}: {note}; {total} sync(s)")
    for s in syncs:
        print(f"  {s['count']} x {s['warning']}\n      from {s['origin']}\n      innermost {s['innermost']}")
    if args.json:
        result = {"machine": common.machine_info(args.device), "label": args.label, "tiny": args.tiny}
        result |= {"note": note, "syncs_total": total, "syncs": syncs}
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    sys.exit(main())
