"""Offline quick-start: scripted LIBERO demos → a small SimVLA trained with lerobot-train →
lerobot-eval in LIBERO, for the trained policy and for the same policy untrained (same episodes).

    python examples/libero_quickstart.py                 # the default run (times below)
    # smoke test:
    python examples/libero_quickstart.py --episodes 2 --steps 20 --eval-episodes 1 --episode-length 30
    # any --policy.* flag:
    python examples/libero_quickstart.py --out outputs/qs_prefix --policy.prefix_cache=true
    # SimVLA 2.0 (a SigLIP tower and a WordPiece tokenizer, both tiny and built offline), same budget:
    python examples/libero_quickstart.py --policy-type simvla2 --out outputs/libero_quickstart_simvla2

Stage times in minutes, measured from a clean clone with the default workload on a 2-core CPU (README,
docs/quickstart_results.json):
  AMD EPYC (Zen 5, AVX-512; bf16 native: AVX512-BF16), 2026-12-24, bfloat16 (dtype=auto): record 3.8,
    train 5.0, evaluate 2.9 + 3.0, 14.8 min in all
  AMD EPYC (Zen 3, AVX2; bf16 not native), 2026-12-22, float32 (dtype=auto): record 6.0, train 9.7,
    evaluate 4.5 + 6.0, 26.4 min in all
  Intel Xeon with AMX (bf16 native), 2026-12-13, bfloat16 (then the default): record 6, train 12,
    evaluate 3 + 3–9, 24–30 min in all
Recording and evaluation are the LIBERO simulator's time.

Everything lands in --out: dataset/, tiny_vlm/, train/ (checkpoints), untrained/ (the same checkpoint with
freshly initialised weights), eval/ and eval_untrained/ (videos, eval_info.json) and summary.json.
Without internet the VLM is a random-init SmolVLM of the real architecture at tiny width (pass
--vlm HuggingFaceTB/SmolVLM-500M-Instruct --load-vlm-weights on a machine that can download it).
"""

import argparse
import json
import os
import time
from pathlib import Path

from lerobot_policy_simvla.dataset_tools.libero.experiment import (
    eval_command,
    record_command,
    run_cli,
    small_simvla_flags,
    train_command,
    untrained_copy,
)

IMAGE = 128  # camera resolution for recording and eval: rendering dominates the wall time on a CPU


def stage(name: str):
    print(f"\n=== {name} ===", flush=True)
    return time.monotonic()


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("outputs/libero_quickstart"))
    p.add_argument("--episodes", type=int, default=10, help="scripted demos to record")
    p.add_argument("--steps", type=int, default=2000, help="lerobot-train steps")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument(
        "--episode-length", type=int, default=200, help="eval step budget (LeRobot's spatial default: 280)"
    )
    p.add_argument(
        "--vlm", default=None, help="VLM hub id or dir (default: a tiny random SmolVLM built offline)"
    )
    p.add_argument("--load-vlm-weights", action="store_true", help="load --vlm's pretrained weights")
    p.add_argument(
        "--policy-type",
        choices=["simvla", "simvla2"],
        default="simvla",
        help="simvla2: SimVLA 2.0 (--vlm is then a SigLIP tower; its tokenizer --tokenizer)",
    )
    p.add_argument(
        "--tokenizer", default=None, help="simvla2's tokenizer (default: a WordPiece built offline)"
    )
    args, train_overrides = p.parse_known_args(argv)
    if any(not a.startswith("--policy.") for a in train_overrides):
        p.error(
            f"unknown arguments {train_overrides}: only --policy.* overrides are passed on to lerobot-train"
        )

    from lerobot_policy_simvla.dataset_tools.libero.offline import prepare_offline_libero
    from lerobot_policy_simvla.dataset_tools.libero.record import DEFAULT_REPO_ID
    from lerobot_policy_simvla.precision import probe_hardware
    from lerobot_policy_simvla.tools.offline_vlm import (
        build_tiny_siglip,
        build_tiny_smolvlm,
        build_wordpiece_tokenizer,
    )

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("HF_HUB_OFFLINE", "1" if args.vlm is None else "0")
    os.environ.setdefault("WANDB_MODE", "disabled")
    prepare_offline_libero()  # env vars and asset links are inherited by the CLI subprocesses below
    times = {}

    t = stage(f"1/4 record {args.episodes} scripted demos (libero_spatial task 0)")
    dataset = out / "dataset"
    if not (dataset / "meta" / "info.json").exists():
        run_cli(
            record_command(
                dataset, args.episodes, [0], IMAGE, args.eval_episodes, report=out / "record_attempts.json"
            ),
            out / "record.log",
        )
    else:
        print(f"reusing {dataset}")
    times["record_s"] = round(time.monotonic() - t)

    label = {"simvla": "SimVLA", "simvla2": "SimVLA 2.0"}[args.policy_type]
    t = stage(f"2/4 train {label} with lerobot-train")
    tokenizer = None
    if args.policy_type == "simvla2":
        vlm = args.vlm or str(build_tiny_siglip(out / "tiny_siglip"))
        tokenizer = args.tokenizer or str(build_wordpiece_tokenizer(out / "tiny_wordpiece"))
    else:
        vlm = args.vlm or str(build_tiny_smolvlm(out / "tiny_vlm"))
    train = out / "train"
    if not (train / "checkpoints" / "last").exists():
        command = train_command(
            small_simvla_flags(vlm, args.load_vlm_weights, tokenizer),
            DEFAULT_REPO_ID,
            dataset,
            args.steps,
            args.batch_size,
            train,
            overrides=train_overrides,
        )
        run_cli(command, out / "train.log")
    times["train_s"] = round(time.monotonic() - t)

    trained = train / "checkpoints" / "last" / "pretrained_model"
    untrained = untrained_copy(trained, out / "untrained")
    results = {}
    for i, (name, checkpoint) in enumerate([("trained", trained), ("untrained", untrained)]):
        t = stage(f"{3 + i}/4 evaluate the {name} policy with lerobot-eval ({args.eval_episodes} episodes)")
        evaluation = out / ("eval" if name == "trained" else "eval_untrained")
        run_cli(
            eval_command(checkpoint, [0], IMAGE, args.eval_episodes, args.episode_length, evaluation),
            out / f"eval_{name}.log",
        )
        times[f"eval_{name}_s"] = round(time.monotonic() - t)
        results[name] = json.loads((evaluation / "eval_info.json").read_text())["overall"]

    cpu = probe_hardware("cpu")
    summary = {
        "cpu": f"{cpu.name} ({cpu.cpu_isa}, bf16 {'native' if cpu.native_bf16()[0] else 'not native'})",
        "policy_type": args.policy_type,
        "success_rate_pct": results["trained"]["pc_success"],
        "untrained_success_rate_pct": results["untrained"]["pc_success"],
        "eval_episodes": results["trained"]["n_episodes"],
        **times,
        "dataset": str(dataset),
        "checkpoint": str(trained),
        "eval_info": str(out / "eval" / "eval_info.json"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(
        f"\n{label} on libero_spatial task 0, {summary['eval_episodes']} episodes: trained "
        f"{summary['success_rate_pct']:.0f}% success, "
        f"untrained {summary['untrained_success_rate_pct']:.0f}% | "
        f"record {times['record_s']}s, train {times['train_s']}s, eval {times['eval_trained_s']}s + "
        f"{times['eval_untrained_s']}s on {summary['cpu']}\nartifacts in {out}"
    )
    return summary


if __name__ == "__main__":
    main()
