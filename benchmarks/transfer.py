"""Transfer: does a pretrained SimVLA fine-tune on a held-out task better than one trained from scratch?

    python benchmarks/transfer.py            # the default run (see docs/learning.md for its time here)
    python benchmarks/transfer.py --quick    # every stage at toy size (the CI test)

Stages, each cached in --out (learning.py's helpers), so that a run that stops resumes where it stopped:
1. record scripted demos: `--demos-pretrain` per pretraining task, and `--demos` of the held-out task; a copy
   of the held-out demos without the wrist camera (LeRobot's `remove_feature`), the changed layout;
2. pretrain SimVLA (the quick-start's small configuration, learning.py's recipe) on the pretraining tasks;
3. train on the held-out demos, `--steps` each: from the pretrained checkpoint (`--policy.path`), from
   scratch with the same configuration, and from the pretrained checkpoint onto the one-camera layout (the
   new-embodiment path of embodiment.py, which logs what it adapts);
4. evaluate every row, and the pretrained checkpoint without fine-tuning, with the real `lerobot-eval` on the
   held-out task's first `--eval-episodes` init states, which no demo used: the same episodes for every row;
5. the table (successes with 95 % Wilson intervals, final loss), printed and written to results.json with
   the loss curves.
"""

from __future__ import annotations

from pathlib import Path

import learning
from figures import wilson
from learning import (
    REPO_ID,
    evaluate,
    expert_success,
    lane_env,
    loss_curve,
    open_run,
    record,
    run_in_lanes,
    run_parser,
    run_size,
    save_results,
    successes,
    train,
)

from lerobot_policy_simvla.dataset_tools.libero.experiment import small_simvla_flags

# held out: task 2, which SimVLA learned best from its own demos in the first run (4/10); the other three
# tasks of that run pretrain. Demos and evaluation episodes as there, but 20 episodes on one task.
FIRST_RUN = learning.DEFAULT  # the first run's recipe: demos per task, steps, batch, image size, budgets
DEFAULT = dict(
    pretrain_tasks="0,1,8",
    task=2,
    demos_pretrain=FIRST_RUN["demos"],
    demos=5,
    pretrain_steps=FIRST_RUN["steps"],
    steps=500,
    batch_size=FIRST_RUN["batch_size"],
    eval_episodes=20,
    episode_length=FIRST_RUN["episode_length"],
    record_steps=FIRST_RUN["record_steps"],
    image=FIRST_RUN["image"],
)
QUICK = DEFAULT | dict(
    pretrain_tasks="0", task=1, demos_pretrain=1, demos=1, pretrain_steps=4, steps=4, batch_size=2,
    eval_episodes=1, episode_length=8,
)  # fmt: skip
DROPPED = "observation.images.image2"  # the wrist camera: the changed layout has only the main view
ONE_CAMERA_ENV = ["--env.camera_name=agentview_image"]  # LeRobot's LIBERO env renders only the main view
# row → its folder: the table's rows, in this order
ROWS = {
    "fine-tuned from pretrained": "pretrained_ft",
    "from scratch": "scratch",
    "fine-tuned from pretrained, one camera": "pretrained_ft_one_camera",
    "pretrained, not fine-tuned": "pretrained",
}
PRETRAINED, SCRATCH, ONE_CAMERA, ZERO_SHOT = ROWS
ADAPTED = "fine-tuning onto a new embodiment"  # the line embodiment.py logs when it adapts a checkpoint


def drop_camera(dataset: Path, dest: Path) -> Path:
    """The same demos without the wrist camera (cached)."""
    if not (dest / "meta" / "info.json").exists():
        from lerobot.datasets.dataset_tools import remove_feature
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        remove_feature(LeRobotDataset(REPO_ID, root=dataset), DROPPED, output_dir=dest, repo_id=REPO_ID)
    return dest


def table(results: dict) -> str:
    rows = ["| row | successes | rate (95 % CI) | final loss |", "|---|---|---|---|"]
    for name, r in results["rows"].items():
        lo, hi = r["ci95"]
        loss = f"{r['final_loss']:.3f}" if r["final_loss"] is not None else "–"
        rows.append(
            f"| {name} | {r['successes']}/{r['episodes']} | {100 * r['rate']:.0f} % "
            f"({100 * lo:.0f}–{100 * hi:.0f}) | {loss} |"
        )
    return "\n".join(rows)


def main(argv=None) -> dict:
    p = run_parser(__doc__, "outputs/transfer", DEFAULT)
    args = p.parse_args(argv)
    size = run_size(args, DEFAULT, QUICK)
    pretrain_tasks, task = [int(t) for t in size["pretrain_tasks"].split(",")], size["task"]
    if task in pretrain_tasks:
        p.error(f"--task {task} is one of --pretrain-tasks {pretrain_tasks}: it would not be held out")

    from lerobot_policy_simvla.tools.offline_vlm import build_tiny_smolvlm

    out = open_run(args.out, size)
    env = lane_env(args.jobs)
    vlm = out / "tiny_vlm"  # random init: both the pretraining and the scratch row start from it
    if not (vlm / "config.json").exists():
        build_tiny_smolvlm(vlm)
    first = size["eval_episodes"]  # lerobot-eval's episode i starts from init state i: demos start after
    pretrain_data, held_out = out / "dataset_pretrain", out / "dataset_held_out"
    one_camera = out / "dataset_held_out_one_camera"
    runs = {name: out / "train" / folder for name, folder in ROWS.items() if name != ZERO_SHOT}
    pretrained = out / "train" / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    checkpoints = {name: run / "checkpoints" / "last" / "pretrained_model" for name, run in runs.items()}
    checkpoints[ZERO_SHOT] = pretrained
    attempts = {}
    flags = [*small_simvla_flags(str(vlm)), "--policy.dtype=float32"]
    steps = size["steps"]

    def record_pretrain():
        attempts["pretrain"] = record(
            pretrain_data, out / "record_pretrain.json", pretrain_tasks, size["demos_pretrain"], first, size
        )

    def record_held_out():
        attempts["held_out"] = record(
            held_out, out / "record_held_out.json", [task], size["demos"], first, size
        )
        drop_camera(held_out, one_camera)

    def pretrain():
        run = pretrained.parents[2]
        train(run, flags, pretrain_data, size, out / "train_pretrain.log", env, size["pretrain_steps"])

    def fine_tune(name: str, dataset: Path):
        run_flags = [f"--policy.path={pretrained}"] if name != SCRATCH else flags
        train(runs[name], run_flags, dataset, size, out / f"train_{ROWS[name]}.log", env, steps)

    def evaluate_row(name: str):
        dest = out / "eval" / ROWS[name]
        flags = ONE_CAMERA_ENV if name == ONE_CAMERA else ()
        evaluate(checkpoints[name], [task], size, dest, out / f"eval_{ROWS[name]}.log", env, flags)

    print(
        f"\n=== transfer: pretrain on tasks {pretrain_tasks}, fine-tune on {size['demos']} demos of task "
        f"{task}, evaluate {size['eval_episodes']} episodes ===",
        flush=True,
    )
    # In this order, so that no lane waits while another step could run (a lane takes the next step and
    # waits for what it needs): the short recording, then the scratch row, fill the second lane.
    run_in_lanes(
        [
            ("record pretrain", record_pretrain, ()),
            ("record held out", record_held_out, ()),
            (f"train {SCRATCH}", lambda: fine_tune(SCRATCH, held_out), ("record held out",)),
            (f"eval {SCRATCH}", lambda: evaluate_row(SCRATCH), (f"train {SCRATCH}",)),
            ("pretrain", pretrain, ("record pretrain",)),
            (f"train {PRETRAINED}", lambda: fine_tune(PRETRAINED, held_out), ("pretrain", "record held out")),
            (
                f"train {ONE_CAMERA}",
                lambda: fine_tune(ONE_CAMERA, one_camera),
                ("pretrain", "record held out"),
            ),
            (f"eval {PRETRAINED}", lambda: evaluate_row(PRETRAINED), (f"train {PRETRAINED}",)),
            (f"eval {ONE_CAMERA}", lambda: evaluate_row(ONE_CAMERA), (f"train {ONE_CAMERA}",)),
            (f"eval {ZERO_SHOT}", lambda: evaluate_row(ZERO_SHOT), ("pretrain",)),
        ],
        args.jobs,
    )

    results = {
        "settings": size,
        "expert_success": {
            "pretrain": expert_success(attempts["pretrain"], pretrain_tasks),
            "held_out": expert_success(attempts["held_out"], [task]),
        },
        "pretrain_loss_curve": loss_curve(out / "train_pretrain.log"),
        "adapted": [
            line
            for line in (out / f"train_{ROWS[ONE_CAMERA]}.log").read_text().splitlines()
            if ADAPTED in line
        ],  # fmt: skip
        "rows": {},
    }
    for name, folder in ROWS.items():
        won, n = successes(out / "eval" / folder / "eval_info.json")[str(task)]
        curve = loss_curve(out / f"train_{folder}.log") if name != ZERO_SHOT else None
        results["rows"][name] = {
            "successes": won,
            "episodes": n,
            "rate": won / n,
            "ci95": wilson(won, n),
            "final_loss": curve[-1][1] if curve else None,
            "loss_curve": curve,
        }
    title = f"held-out task {task}: {size['demos']} demos, {steps} steps"
    results = save_results(out, results, table, title)
    print(f"\nadapted: {results['adapted']}\nresults in {out}")
    return results


if __name__ == "__main__":
    main()
