"""The latency a robot sees: real `lerobot-rollout` runs of SimVLA and SmolVLA at real size on the fake robot.

    python benchmarks/bench.py --rollout [--fps 10] [--duration 40]

Each policy is saved as a checkpoint (random weights, real size, LeRobot defaults otherwise) whose features
are the fake robot's (lerobot_robot_simvla_fake, beside this file: two cameras, 7 joints + gripper). Then the
real console script runs it with sync inference and with Real-Time Chunking, one process per run. The robot
logs the time of every action it receives; from that log come the actions delivered per second and the time
between consecutive actions (mean, p95, max). Model loading happens before the control loop starts and is
not counted; the first chunk is (a robot waits for it too).
"""

import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

import common
import lerobot_robot_simvla_fake as fake
import torch

# the fake robot's folder on PYTHONPATH: lerobot-rollout finds the plugin by the dist-info there
PLUGIN_PATH = Path(fake.__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# row → (checkpoint, extra lerobot-rollout flags): the defaults, and SimVLA with its bf16 inference switch
RUNS = {
    "SimVLA-L": ("simvla", ()),
    "SimVLA-L bf16": ("simvla", ("--policy.inference_bf16=true",)),
    "SmolVLA": ("smolvla", ()),
}
MODES = {
    "sync": ("--inference.type=sync",),
    # the horizon is SimVLA's whole 10-action chunk; LeRobot's default queue_threshold (30) stays, so SimVLA
    # re-plans as soon as a chunk is in and SmolVLA when 30 of its 50 actions are left
    "rtc": ("--inference.type=rtc", "--inference.rtc.execution_horizon=10"),
}


def save_checkpoints(assets: dict[str, Path], root: Path) -> dict[str, Path]:
    """SimVLA-L (the config's defaults) and SmolVLA (its defaults) with the fake robot's features."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy

    inputs, outputs = fake.policy_features(fake.SimVLAFakeRobot(fake.SimVLAFakeRobotConfig()))
    dims = {"observation.state": inputs["observation.state"].shape[0], "action": outputs["action"].shape[0]}
    stats = {k: {"mean": torch.zeros(d), "std": torch.ones(d)} for k, d in dims.items()}
    kw = dict(device="cpu", input_features=inputs, output_features=outputs)
    configs = {
        "simvla": SimVLAConfig(vlm_model_name=str(assets["simvla_vlm"]), load_vlm_weights=False, **kw),
        "smolvla": SmolVLAConfig(vlm_model_name=str(assets["smolvla_vlm"]), load_vlm_weights=False, **kw),
    }
    paths = {}
    for name, cfg in configs.items():
        policy = (SimVLAPolicy if name == "simvla" else SmolVLAPolicy)(cfg)
        paths[name] = root / name / "pretrained_model"
        policy.save_pretrained(paths[name])
        for pipeline in make_pre_post_processors(cfg, dataset_stats=stats):
            pipeline.save_pretrained(paths[name])
        del policy
    return paths


def rollout(checkpoint: Path, flags, fps: int, duration: float, workdir: Path) -> dict:
    """One real lerobot-rollout process; the robot's action log → delivered rate and gaps."""
    workdir.mkdir(parents=True, exist_ok=True)
    actions = workdir / "actions.jsonl"
    pythonpath = os.pathsep.join(p for p in (str(PLUGIN_PATH), os.environ.get("PYTHONPATH")) if p)
    proc = subprocess.run(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=base",
            "--robot.type=simvla_fake",
            f"--robot.action_log={actions}",
            f"--robot.calibration_dir={workdir / 'calibration'}",
            f"--policy.path={checkpoint}",
            f"--task={common.TASK}",
            f"--fps={fps}",
            f"--duration={duration}",
            "--play_sounds=false",
            "--return_to_initial_position=false",
            *flags,
        ],
        capture_output=True,
        text=True,
        cwd=workdir,
        env={**os.environ, "PYTHONPATH": pythonpath},
    )
    errors = proc.stderr.count("RTC inference error")
    # LeRobot's RTC thread gets 3 s to join at the end; a longer chunk is still running then, and the process
    # aborts at exit ("terminate called without an active exception") after the rollout itself finished
    finished = "Rollout finished" in proc.stderr
    if proc.returncode != 0 and not finished:
        return {"status": f"exit {proc.returncode}", "log": proc.stderr[-3000:]}
    times = [json.loads(line)["t"] for line in actions.read_text().splitlines()] if actions.exists() else []
    gaps = sorted(b - a for a, b in zip(times, times[1:], strict=False))
    status = "ok" if proc.returncode == 0 else f"ok, exit {proc.returncode} at teardown"
    row = {"status": status, "actions": len(times), "rtc_errors": errors, "ticks": int(fps * duration)}
    if times:
        row["actions_per_s"] = len(times) / duration
    if gaps:
        row |= {
            "gap_mean_ms": 1e3 * statistics.fmean(gaps),
            "gap_p95_ms": 1e3 * gaps[min(len(gaps) - 1, math.ceil(0.95 * len(gaps)) - 1)],
            "gap_max_ms": 1e3 * gaps[-1],
        }
    return row


def report(results: dict, info: dict, fps: int, duration: float) -> str:
    lines = [
        f"\nlerobot-rollout on the fake robot at {fps} fps for {duration:.0f} s per run, random weights at "
        f"real size, {info['cpu']}, {info['cores']} cores, torch {info['torch']}; load avg start "
        f"{info['load_avg_start'][0]:.1f}, end {info['load_avg_end'][0]:.1f}\n",
        "| policy | mode | actions/s (of "
        f"{fps}) | between actions: mean / p95 / max ms | actions delivered | RTC errors | exit |",
        "|---|---|---|---|---|---|---|",
    ]
    for (label, mode), r in results.items():
        if not r["status"].startswith("ok"):
            lines.append(f"| {label} | {mode} | {r['status']} | — | — | — | — |")
            continue
        gaps = (
            f"{r['gap_mean_ms']:.0f} / {r['gap_p95_ms']:.0f} / {r['gap_max_ms']:.0f}"
            if "gap_mean_ms" in r
            else "—"
        )
        rate = f"{r['actions_per_s']:.2f}" if "actions_per_s" in r else "0"
        delivered = f"{r['actions']} of {r['ticks']} ticks"
        exit_note = "0" if r["status"] == "ok" else r["status"].rpartition("exit ")[2]
        lines.append(
            f"| {label} | {mode} | {rate} | {gaps} | {delivered} | {r['rtc_errors']} | {exit_note} |"
        )
    return "\n".join(lines)


def run(assets: dict[str, Path], root: Path, fps: int, duration: float, log) -> dict:
    checkpoints = save_checkpoints(assets, root)
    log(f"saved checkpoints: {sorted(checkpoints)}")
    results = {}
    for label, (ckpt, extra) in RUNS.items():
        for mode, flags in MODES.items():
            row = rollout(
                checkpoints[ckpt], [*flags, *extra], fps, duration, root / f"{label}_{mode}".replace(" ", "_")
            )
            results[(label, mode)] = row
            log(f"{label} {mode}: { ({k: v for k, v in row.items() if k != 'log'}) }")
    return results
