"""Learning, head to head: SimVLA, SmolVLA and ACT on the same scripted multi-task LIBERO data and budget.

    python benchmarks/learning.py                  # the default run (see docs/learning.md for its time here)
    python benchmarks/learning.py --quick          # every stage at toy size (the CI test)

Stages, each cached in --out so that a run that stops resumes where it stopped:
1. record scripted demos of `--tasks` (libero_spatial) through LeRobot's own LIBERO env; the expert's own
   success rate per task, and whether the first frame alone tells the tasks apart;
2. train SimVLA (the quick-start's small configuration), SmolVLA (LeRobot's `smolvla` on a random-init
   SmolVLM of the same tiny architecture and image size, its VLM trained) and ACT (LeRobot's `act`,
   no pretrained backbone) with the real `lerobot-train`, fp32, the same steps and batch size;
3. evaluate each, and the untrained SimVLA as the floor, with the real `lerobot-eval` on init states the
   demos did not use: the same episodes for every policy; and the variants (`VARIANTS`): SimVLA with one
   small-data setting changed each, and SmolVLA with about SimVLA's trainable parameters, trained and
   evaluated the same way (`--rows` picks the rows);
4. time one training step and one chunk of each policy, alone on the machine;
5. the table (success per task and overall with 95 % Wilson intervals, final loss, times, trainable
   parameters), printed and written to results.json with every training's loss curve, computed from the
   stages' outputs, and its picture, results.png (figures.py).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from figures import render, wilson

from lerobot_policy_simvla.dataset_tools.libero.experiment import (
    BIN,
    SUITE,
    eval_command,
    record_command,
    run_cli,
    small_simvla_flags,
    train_command,
    untrained_copy,
)

REPO_ID = "local/libero_spatial_scripted"
POLICIES = ("SimVLA", "SmolVLA", "ACT")
FLOOR = "SimVLA untrained"
# The second run: SimVLA with one setting changed each, for what a small dataset and a random-init VLM need.
VLM_LR = "SimVLA VLM-LR-1.0"  # the VLM at the head's LR: T6's 0.1 x assumes a pretrained VLM
REPLAN = "SimVLA replan-1"  # SimVLA's own checkpoint, re-planning after every action instead of every 5
# SmolVLA with about SimVLA's trainable parameters (3.05 M against 3.45 M): its expert is 0.75 x the VLM's
# width by default, 48 wide on the tiny VLM (0.19 M in all); 6 x makes it 384 wide on the same VLM.
WIDE = "SmolVLA expert-x6"
# rows trained anew: the policy whose flags they start from, and the lerobot-train flags they add
TRAIN_FLAGS = {VLM_LR: ("SimVLA", ["--policy.vlm_lr_multiplier=1.0"])}
TRAIN_FLAGS[WIDE] = ("SmolVLA", ["--policy.expert_width_multiplier=6"])
EVAL_FLAGS = {REPLAN: ["--policy.n_action_steps=1"]}  # SimVLA's checkpoint, with these lerobot-eval flags
VARIANTS = (*TRAIN_FLAGS, *EVAL_FLAGS)
TRAINED = (*POLICIES, *TRAIN_FLAGS)
ROWS = (*POLICIES, FLOOR, *VARIANTS)
# episode_length: lerobot-eval's step budget (LeRobot's libero_spatial default: 280); record_steps: the
# scripted expert's per attempt (its demos take 80-150 steps)
DEFAULT = dict(
    tasks="0,1,2,8",
    demos=10,
    steps=1000,
    batch_size=8,
    eval_episodes=10,
    episode_length=160,
    record_steps=160,
    image=64,
)
SAVE_EVERY = 1000  # steps between a training's saves: what a stopped run loses
RESUMED = "# resumed at step"  # the line train() writes into a training's log before a resumed part
QUICK = DEFAULT | dict(tasks="0,1", demos=1, steps=4, batch_size=2, eval_episodes=1, episode_length=8)


def train_flags(policy: str, vlm: Path, smolvla_vlm: Path, image: int) -> list[str]:
    """Each policy's own configuration; only the data, steps, batch, image size and precision are shared."""
    if policy in TRAIN_FLAGS:
        base, extra = TRAIN_FLAGS[policy]
        return [*train_flags(base, vlm, smolvla_vlm, image), *extra]
    if policy == "SimVLA":
        return [*small_simvla_flags(str(vlm)), "--policy.dtype=float32"]
    if policy == "SmolVLA":
        return [
            "--policy.type=smolvla",
            f"--policy.vlm_model_name={smolvla_vlm}",
            "--policy.load_vlm_weights=false",
            "--policy.freeze_vision_encoder=false",  # frozen random features are no baseline
            "--policy.train_expert_only=false",
            f"--policy.resize_imgs_with_padding=[{image},{image}]",
        ]
    return ["--policy.type=act", "--policy.pretrained_backbone_weights=null"]  # no download here


def folder(name: str) -> str:
    return name.replace(" ", "_")


def layout_identifies_task(dataset: Path) -> dict:
    """The share of demos whose nearest other first frame (pixels of the main camera) is of the same task: how
    plainly the scene layout shows the task, which is all that a policy without language (ACT) can go on."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=dataset)
    firsts, tasks = [], []
    for ep in range(ds.num_episodes):
        frame = ds[int(ds.meta.episodes[ep]["dataset_from_index"])]
        firsts.append(frame["observation.images.image"].flatten().numpy())
        tasks.append(frame["task"])
    x = np.stack(firsts)
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    hits = [tasks[i] == tasks[int(d[i].argmin())] for i in range(len(tasks))]
    return {"first_frame_1nn_accuracy": sum(hits) / len(hits), "demos": len(hits)}


def loss_curve(train_log: Path) -> list[tuple[int, float]]:
    """(step, loss) of every step lerobot-train logged: the mean over each log interval. The steps are counted
    from the log frequency, since the log rounds them ("step:1K"); a resumed part counts on from its save
    and replaces what the stopped part logged after it."""
    text = train_log.read_text()
    every = int(re.search(r"--log_freq=(\d+)", text).group(1))  # the command line heads the log
    parts = re.split(rf"^{RESUMED} (\d+)$", text, flags=re.M)  # [first part, save step, its part, ...]
    curve = []
    for start, part in zip([0, *map(int, parts[1::2])], parts[0::2], strict=True):
        losses = re.findall(r"\bloss:([0-9.]+)", part)  # not l1_loss, kld_loss
        curve = [p for p in curve if p[0] <= start] + [
            (start + (i + 1) * every, float(x)) for i, x in enumerate(losses)
        ]
    if not curve:
        raise RuntimeError(f"{train_log} logs no loss: did lerobot-train run?")
    return curve


def time_policy(checkpoint: Path, dataset: Path, batch_size: int, repeats: int) -> dict:
    """Median time of one training step at `batch_size` (a batch loaded and preprocessed, forward, backward,
    optimizer step) and of one chunk (`predict_action_chunk`, batch 1), plus the trainable parameter count, on
    the loaded checkpoint."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path = checkpoint
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    preprocess, _ = make_pre_post_processors(cfg, pretrained_path=checkpoint)
    meta = LeRobotDatasetMetadata(REPO_ID, root=dataset)
    ds = LeRobotDataset(REPO_ID, root=dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    loader = iter(torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, drop_last=True))
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())

    def train_step():
        loss, _ = policy.forward(preprocess(next(loader)))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()

    policy.train()
    step_s = _median_seconds(train_step, repeats)
    policy.eval()
    frame = ds[0]
    observation = preprocess(
        {k: v for k, v in frame.items() if k.startswith("observation.")} | {"task": frame["task"]}
    )
    with torch.inference_mode():
        chunk_s = _median_seconds(lambda: policy.predict_action_chunk(observation), repeats)
    return {
        "train_step_s": step_s,
        "chunk_s": chunk_s,
        "action_s": chunk_s / cfg.n_action_steps,  # a chunk is computed once per n_action_steps actions
        "n_action_steps": cfg.n_action_steps,
        "chunk_size": cfg.chunk_size,
        "trainable_params": sum(p.numel() for p in policy.parameters() if p.requires_grad),
    }


QUIET_LOAD = 0.6  # a 1-minute load average under which the machine times nothing else


def wait_until_quiet(limit_s: float, load: float = QUIET_LOAD) -> float:
    """Timings mean nothing while another job shares the cores: wait up to `limit_s` for the 1-minute load
    average to fall below `load`; returns the load average it starts at."""
    deadline = time.monotonic() + limit_s
    while os.getloadavg()[0] > load and time.monotonic() < deadline:
        print(f"waiting for a quiet machine (load average {os.getloadavg()[0]:.2f})", flush=True)
        time.sleep(20)
    return os.getloadavg()[0]


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def table(results: dict) -> str:
    tasks = results["tasks"]
    head = ["policy", *(f"task {t}" for t in tasks), "overall (95 % CI)", "final loss", "train s/step",
            "chunk s", "ms/action", "trainable params"]  # fmt: skip
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results["policies"].items():
        per_task = [f"{s}/{n}" for s, n in (r["per_task"][str(t)] for t in tasks)]
        lo, hi = r["overall_ci95"]
        timing = r.get("timing")
        rows.append(
            "| "
            + " | ".join(
                [
                    name,
                    *per_task,
                    f"{100 * r['overall']:.0f} % ({100 * lo:.0f}–{100 * hi:.0f})",
                    f"{r['final_loss']:.3f}" if r.get("final_loss") is not None else "–",
                    f"{timing['train_step_s']:.2f}" if timing else "–",
                    f"{timing['chunk_s']:.3f}" if timing else "–",
                    f"{1000 * timing['action_s']:.1f}" if timing else "–",
                    f"{timing['trainable_params'] / 1e6:.2f} M" if timing else "–",
                ]
            )
            + " |"
        )
    return "\n".join(rows)


def successes(eval_info: Path) -> dict[str, tuple[int, int]]:
    """Task id → (successes, episodes), read from lerobot-eval's eval_info.json."""
    info = json.loads(eval_info.read_text())
    return {
        str(t["task_id"]): (sum(t["metrics"]["successes"]), len(t["metrics"]["successes"]))
        for t in info["per_task"]
    }


def open_run(out: Path, size: dict) -> Path:
    """The run's folder, set up for the offline CLIs; refuses a folder whose cached stages had other
    settings, since their outputs would be mixed with this run's."""
    from lerobot_policy_simvla.dataset_tools.libero.offline import prepare_offline_libero

    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("WANDB_MODE", "disabled")
    prepare_offline_libero()  # env vars and asset links are inherited by the CLI subprocesses
    settings = out / "settings.json"
    cached = json.loads(settings.read_text()) if settings.exists() else size
    if cached != size:
        raise SystemExit(
            f"{out} holds the stages of a run with other settings ({json.dumps(cached)}): its cached "
            "outputs would be mixed with this run's. Pass a new --out, or the same settings to resume it"
        )
    settings.write_text(json.dumps(size, indent=1))
    return out


def record(
    dataset: Path, attempts_file: Path, tasks: list[int], demos: int, first_init_state: int, size: dict
) -> list[dict]:
    """Scripted demos of `tasks` into `dataset`, from `first_init_state` on; returns every attempt of the
    expert, cached in `attempts_file`."""
    if not attempts_file.exists():
        if dataset.exists():  # a recording that stopped half-way: LeRobotDataset.create needs a new folder
            shutil.rmtree(dataset)
        command = record_command(
            dataset, demos, tasks, size["image"], first_init_state, attempts_file, size["record_steps"]
        )
        run_cli(command, attempts_file.with_suffix(".log"))
    return json.loads(attempts_file.read_text())


def expert_success(attempts: list[dict], tasks: list[int]) -> dict[str, tuple[int, int]]:
    return {
        str(t): (
            sum(a["success"] for a in attempts if a["task_id"] == t),
            sum(a["task_id"] == t for a in attempts),
        )
        for t in tasks
    }


def lane_env(jobs: int) -> dict[str, str]:
    """Lanes side by side get one core each (torch's threads and the software renderer's, llvmpipe)."""
    return os.environ | ({"OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"} if jobs > 1 else {})


def train(run: Path, flags: list[str], dataset: Path, size: dict, log: Path, env: dict, steps: int) -> Path:
    """lerobot-train into `run`, saving every SAVE_EVERY steps, and returns the checkpoint. Cached: a finished
    run is kept, and one that stopped resumes from its last save (`--resume=true`, its log continued)."""
    last = run / "checkpoints" / "last"
    saved = (
        json.loads((last / "training_state" / "training_step.json").read_text())["step"]
        if last.exists()
        else 0
    )
    if saved < steps:
        prefix = f"[{run.name}] "
        if saved:
            with open(log, "a") as f:
                f.write(f"{RESUMED} {saved}\n")  # loss_curve's marker
            resume = [str(BIN / "lerobot-train"), f"--config_path={last}/pretrained_model/train_config.json"]
            run_cli([*resume, "--resume=true"], log, prefix, env, append=True)
        else:
            shutil.rmtree(run, ignore_errors=True)  # lerobot-train refuses an existing output dir
            save = [f"--save_freq={min(steps, SAVE_EVERY)}"]
            command = train_command(
                [*flags, "--seed=1000"], REPO_ID, dataset, steps, size["batch_size"], run, save
            )
            run_cli(command, log, prefix, env)
    return last / "pretrained_model"


def evaluate(
    checkpoint: Path, tasks: list[int], size: dict, dest: Path, log: Path, env: dict, flags=()
) -> Path:
    """lerobot-eval into `dest` (cached by its eval_info.json), `size["eval_episodes"]` per task."""
    if not (dest / "eval_info.json").exists():
        command = eval_command(
            checkpoint, tasks, size["image"], size["eval_episodes"], size["episode_length"], dest, flags
        )
        run_cli(command, log, prefix=f"[{dest.name}] ", env=env)
    return dest / "eval_info.json"


def run_in_lanes(steps: list[tuple[str, object, tuple[str, ...]]], jobs: int) -> None:
    """Run (key, function, keys it waits for) steps in `jobs` lanes, in the list's order. A step that fails
    still releases the steps after it, which then fail instead of waiting; the first failure is re-raised."""
    done = {key: threading.Event() for key, _, _ in steps}

    def run(step):
        key, fn, after = step
        try:
            for k in after:
                done[k].wait()
            fn()
        finally:
            done[key].set()

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(run, steps))  # list(): re-raises a failed step here


def run_parser(doc: str, out: str, default: dict) -> argparse.ArgumentParser:
    """The flags of a run: its folder, --quick, one flag per size setting, the lanes."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path(out))
    p.add_argument("--quick", action="store_true", help="every stage at toy size (a smoke test)")
    for key, value in default.items():
        p.add_argument(f"--{key.replace('_', '-')}", type=type(value), default=None, help=f"default {value}")
    p.add_argument("--jobs", type=int, default=2, help="trainings and evaluations side by side (2 cores)")
    return p


def run_size(args, default: dict, quick: dict) -> dict:
    """The size settings: --quick's or the defaults, each overridden by its flag."""
    base = quick if args.quick else default
    return {k: getattr(args, k) if getattr(args, k) is not None else v for k, v in base.items()}


def save_results(out: Path, results: dict, table_of, title: str) -> dict:
    """results.json, then the table and the picture (results.png) from what the file holds: lists, string
    keys, as a reader of the JSON gets them."""
    (out / "results.json").write_text(json.dumps(results, indent=1))
    results = json.loads((out / "results.json").read_text())
    print(table_of(results))
    render(results, out / "results.png", title)
    return results


def main(argv=None) -> dict:
    p = run_parser(__doc__, "outputs/learning", DEFAULT)
    p.add_argument(
        "--rows", default=",".join(ROWS), help=f"comma-separated rows to run, in the table's order; of {ROWS}"
    )
    p.add_argument("--timing-repeats", type=int, default=10)
    args = p.parse_args(argv)
    size = run_size(args, DEFAULT, QUICK)
    tasks = [int(t) for t in size["tasks"].split(",")]
    rows = args.rows.split(",")
    if unknown := set(rows) - set(ROWS):
        p.error(f"--rows: unknown {sorted(unknown)}; choose from {ROWS}")

    from lerobot_policy_simvla.tools.offline_vlm import build_tiny_smolvlm, build_tiny_smolvlm2

    out = open_run(args.out, size)
    print(f"\n=== 1/5 record {size['demos']} scripted demos per task, {SUITE} tasks {tasks} ===", flush=True)
    dataset = out / "dataset"
    attempts = record(
        dataset, out / "record_attempts.json", tasks, size["demos"], size["eval_episodes"], size
    )
    expert = expert_success(attempts, tasks)
    layout = layout_identifies_task(dataset)

    print(
        "\n=== 2-3/5 train each policy with lerobot-train (fp32, same steps and batch), then evaluate it "
        f"with lerobot-eval ({size['eval_episodes']} episodes per task) ===",
        flush=True,
    )
    vlm, smolvla_vlm = out / "tiny_vlm", out / "tiny_smolvla_vlm"  # random init, the same tiny architecture
    if not (smolvla_vlm / "config.json").exists():
        build_tiny_smolvlm(vlm)
        build_tiny_smolvlm2(smolvla_vlm)
    # each row and the training run whose config (and, but for the floor, weights) it evaluates
    trainer = {name: name for name in TRAINED} | {FLOOR: "SimVLA"} | dict.fromkeys(EVAL_FLAGS, "SimVLA")
    trainer = {name: trainer[name] for name in rows}
    checkpoints = {
        name: out / "train" / folder(run) / "checkpoints" / "last" / "pretrained_model"
        for name, run in trainer.items()
    }
    if FLOOR in rows:
        checkpoints[FLOOR] = out / "untrained" / "pretrained_model"
    evals = {name: out / "eval" / folder(name) for name in checkpoints}
    env = lane_env(args.jobs)  # the times in the table come from stage 4, measured alone

    def train_row(name: str) -> None:
        flags = train_flags(name, vlm, smolvla_vlm, size["image"])
        train(
            out / "train" / folder(name),
            flags,
            dataset,
            size,
            out / f"train_{folder(name)}.log",
            env,
            size["steps"],
        )

    def evaluate_row(name: str) -> None:
        if name == FLOOR and not (checkpoints[FLOOR] / "model.safetensors").exists():
            untrained_copy(
                checkpoints["SimVLA"], checkpoints[FLOOR]
            )  # SimVLA's config and stats, fresh weights
        log = out / f"eval_{evals[name].name}.log"
        evaluate(checkpoints[name], tasks, size, evals[name], log, env, EVAL_FLAGS.get(name, []))

    # An order that keeps both lanes busy (ACT trains slowest here) and gives the baselines' results first.
    order = [("train", "SimVLA"), ("train", "SmolVLA"), ("eval", "SmolVLA"), ("train", "ACT")]
    order += [("eval", "SimVLA"), ("eval", "ACT"), ("train", WIDE), ("eval", FLOOR), ("eval", WIDE)]
    order += [("train", VLM_LR), ("eval", REPLAN), ("eval", VLM_LR)]
    needed = set(trainer.values())
    run_in_lanes(
        [(f"train {n}", lambda n=n: train_row(n), ()) for what, n in order if what == "train" and n in needed]
        + [
            (f"eval {n}", lambda n=n: evaluate_row(n), (f"train {trainer[n]}",))
            for what, n in order
            if what == "eval" and n in trainer
        ],
        args.jobs,
    )

    print("\n=== 4/5 time one training step and one chunk of each policy ===", flush=True)
    timing_file = out / "timing.json"
    timing = json.loads(timing_file.read_text()) if timing_file.exists() else {}
    for name in (n for n in TRAINED if n in needed):
        if name not in timing:
            load = wait_until_quiet(0 if args.quick else 900)
            if load > QUIET_LOAD and not args.quick:
                raise SystemExit(
                    f"stage 4 times each policy alone, but the load average is {load:.2f} after 15 min: "
                    "rerun the same command when nothing else runs (every other stage is cached)"
                )
            timing[name] = time_policy(checkpoints[name], dataset, size["batch_size"], args.timing_repeats)
            timing[name]["load_average_at_start"] = load
            timing_file.write_text(json.dumps(timing, indent=1))
    if REPLAN in rows:  # the same checkpoint and chunk as SimVLA's, one chunk per executed action
        timing[REPLAN] = timing["SimVLA"] | {"action_s": timing["SimVLA"]["chunk_s"], "n_action_steps": 1}

    print("\n=== 5/5 the table ===", flush=True)
    results = {
        "settings": size,
        "tasks": tasks,
        "expert_success": expert,
        "layout": layout,
        "policies": {},
    }
    for name in checkpoints:
        per_task = successes(evals[name] / "eval_info.json")
        won, n = sum(s for s, _ in per_task.values()), sum(k for _, k in per_task.values())
        curve = loss_curve(out / f"train_{folder(trainer[name])}.log") if name != FLOOR else None
        results["policies"][name] = {
            "per_task": per_task,
            "overall": won / n,
            "overall_ci95": wilson(won, n),
            "episodes": n,
            "final_loss": curve[-1][1] if curve else None,
            "loss_curve": curve,
            "timing": timing.get(name),
        }
    results = save_results(out, results, table, f"{size['steps']} steps at batch {size['batch_size']}")
    print(f"\nexpert success per task: {expert}; first-frame 1-NN task accuracy {layout}\nresults in {out}")
    return results


if __name__ == "__main__":
    main()
