"""`lerobot-rollout` end to end on the fake robot `simvla_fake` (benchmarks/): the real console script
runs a tiny SimVLA checkpoint whose features are the ones rollout builds from the robot, with sync
inference and with Real-Time Chunking. The robot logs every action it receives; the plugin's probe logs every
predict_action_chunk call (SIMVLA_FAKE_CHUNK_LOG)."""

import json
import math
import os
import subprocess
import time
from pathlib import Path

import lerobot_robot_simvla_fake as fake  # benchmarks/, on sys.path by pyproject's pytest `pythonpath`
import pytest
import torch
from conftest import BIN, tiny_policy_of
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_policy_simvla import make_simvla_pre_post_processors

# the fake robot's folder on PYTHONPATH: lerobot-rollout finds the plugin by the dist-info there
PLUGIN_PATH = Path(fake.__file__).resolve().parents[1]
FPS, DURATION = 20, 3.0  # 60 control ticks
BOUND_S = 150  # the whole lerobot-rollout process, imports and policy loading included
ACTION_MEAN, ACTION_STD = 1.0, 0.01  # delivered actions land near 1.0: rollout ran the postprocessor
EXECUTION_HORIZON = 8
BOTH_TYPES = pytest.mark.parametrize("robot_checkpoint", ["simvla", "simvla2"], indirect=True)


@pytest.fixture(scope="module")
def robot_checkpoint(request, tmp_path_factory):
    """A SimVLA (or, with the parameter "simvla2", a SimVLA 2.0) whose input/output features are what
    lerobot-rollout derives from simvla_fake."""
    tmp = tmp_path_factory.mktemp("rollout_ckpt")
    robot = fake.SimVLAFakeRobot(fake.SimVLAFakeRobotConfig(calibration_dir=tmp / "calibration"))
    inputs, outputs = fake.policy_features(robot)
    action_dim = len(robot.action_features)
    torch.manual_seed(0)
    policy_type = getattr(request, "param", "simvla")
    policy = tiny_policy_of(policy_type, request, input_features=inputs, output_features=outputs).eval()
    config = policy.config
    assert config.input_features["observation.images.front"].shape == (3, 48, 64)
    assert config.input_features["observation.state"].shape == (8,) and action_dim == 8
    stats = {
        "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
        "action": {
            "mean": torch.full((action_dim,), ACTION_MEAN),
            "std": torch.full((action_dim,), ACTION_STD),
        },
    }
    path = tmp / "pretrained_model"
    policy.save_pretrained(path)
    for pipeline in make_simvla_pre_post_processors(policy.config, stats):
        pipeline.save_pretrained(path)
    return path, list(robot.action_features), policy.config


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def rollout_command(checkpoint: Path, tmp_path: Path, duration: float, *flags: str) -> dict:
    """subprocess keyword arguments for lerobot-rollout on the fake robot, logging to tmp_path."""
    pythonpath = os.pathsep.join(p for p in (str(PLUGIN_PATH), os.environ.get("PYTHONPATH")) if p)
    chunks = tmp_path / "chunks.jsonl"
    args = [
        str(BIN / "lerobot-rollout"),
        "--strategy.type=base",  # no dataset, nothing recorded or pushed
        "--robot.type=simvla_fake",
        f"--robot.action_log={tmp_path / 'actions.jsonl'}",
        f"--robot.calibration_dir={tmp_path / 'calibration'}",
        f"--policy.path={checkpoint}",
        "--task=pick up the black bowl",
        f"--fps={FPS}",
        f"--duration={duration}",
        "--play_sounds=false",
        "--return_to_initial_position=false",  # its 3 s of interpolated actions would also be logged
        *flags,
    ]
    env = {**os.environ, "PYTHONPATH": pythonpath, "SIMVLA_FAKE_CHUNK_LOG": str(chunks)}
    return dict(args=args, text=True, cwd=tmp_path, env=env)


def run_rollout(checkpoint: Path, tmp_path: Path, *flags: str):
    actions, chunks = tmp_path / "actions.jsonl", tmp_path / "chunks.jsonl"
    start = time.monotonic()
    proc = subprocess.run(
        **rollout_command(checkpoint, tmp_path, DURATION, *flags), capture_output=True, timeout=BOUND_S
    )
    elapsed = time.monotonic() - start
    log = f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    assert proc.returncode == 0, f"lerobot-rollout failed ({proc.returncode}) after {elapsed:.0f} s:\n{log}"
    assert "Duration limit reached" in proc.stderr, log
    assert "Traceback" not in proc.stderr and "RTC inference error" not in proc.stderr, log
    chunk_records = [r for r in read_jsonl(chunks) if "event" not in r]  # not the drop_queued_actions lines
    return read_jsonl(actions), chunk_records, log


def check_actions(actions: list[dict], keys: list[str], log: str) -> None:
    ticks = FPS * DURATION
    # one action per control tick at most; the first ticks may pass before the first chunk arrives
    assert 0.4 * ticks <= len(actions) <= ticks + 1, f"{len(actions)} actions for {ticks:.0f} ticks\n{log}"
    for record in actions:
        assert list(record["action"]) == keys, record
        values = torch.tensor(list(record["action"].values()))
        assert values.shape == (len(keys),) and torch.isfinite(values).all(), record
        assert (values - ACTION_MEAN).abs().max() < 0.5, record  # unnormalised by the saved stats
    times = [r["t"] for r in actions]
    assert times == sorted(times)


@pytest.mark.timeout(300)
@BOTH_TYPES
def test_rollout_sync(robot_checkpoint, tmp_path):
    checkpoint, keys, config = robot_checkpoint
    actions, chunks, log = run_rollout(checkpoint, tmp_path, "--inference.type=sync")
    check_actions(actions, keys, log)
    # select_action's receding horizon: one chunk per n_action_steps delivered actions, no RTC
    assert len(chunks) == math.ceil(len(actions) / config.n_action_steps), (len(chunks), len(actions))
    for chunk in chunks:
        assert chunk["shape"] == [1, config.chunk_size, len(keys)] and chunk["finite"], chunk
        assert not chunk["rtc_enabled"] and chunk["prev_len"] is None, chunk


@pytest.mark.timeout(300)
@BOTH_TYPES
def test_rollout_rtc(robot_checkpoint, tmp_path):
    checkpoint, keys, config = robot_checkpoint
    actions, chunks, log = run_rollout(
        checkpoint,
        tmp_path,
        "--inference.type=rtc",
        f"--inference.rtc.execution_horizon={EXECUTION_HORIZON}",
        "--inference.rtc.max_guidance_weight=10.0",
        "--inference.queue_threshold=5",  # re-plan when half the 10-action chunk is left
    )
    check_actions(actions, keys, log)
    assert len(chunks) >= 5, f"{len(chunks)} chunks predicted in {DURATION} s\n{log}"
    for chunk in chunks:
        assert chunk["shape"] == [1, config.chunk_size, len(keys)] and chunk["finite"], chunk
        assert chunk["rtc_enabled"], chunk
    assert chunks[0]["prev_len"] is None  # the first chunk has nothing to continue
    for chunk in chunks[1:]:
        # each later chunk continues the previous one's leftover (padded to the execution horizon), with
        # inference_delay = ceil(max latency so far × fps) >= 1...
        assert chunk["prev_len"] == EXECUTION_HORIZON and chunk["inference_delay"] >= 1, chunk
        # ...and its first inference_delay actions are guided onto it (normalised units; unguided ~1)
        assert chunk["prefix_gap"] < 0.2, chunk


def wait_for(condition, what: str, proc: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"lerobot-rollout never got to: {what}\n{proc.stdout.read()[-6000:]}")
        time.sleep(0.2)


@pytest.mark.timeout(300)
@pytest.mark.skipif(
    not hasattr(PreTrainedPolicy, "drop_queued_actions"), reason="interactive rollout is LeRobot main's"
)
@BOTH_TYPES
def test_interactive_rollout_drops_the_queued_actions_when_the_task_changes(robot_checkpoint, tmp_path):
    """lerobot-rollout --interactive=true, the operator typing /start, then a new instruction mid-run: the
    actions SimVLA queued under the old one are dropped (LeRobot's drop_queued_actions clears the policy's
    _action_queue), and the next chunk is planned for the new instruction."""
    checkpoint, _, config = robot_checkpoint
    actions, chunks = tmp_path / "actions.jsonl", tmp_path / "chunks.jsonl"
    new_task = "put the bowl on the plate"
    command = rollout_command(checkpoint, tmp_path, 0, "--inference.type=sync", "--interactive=true")
    proc = subprocess.Popen(
        **command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    try:
        proc.stdin.write("/start\n")
        proc.stdin.flush()
        wait_for(lambda: len(read_jsonl(actions)) >= 2 * config.n_action_steps, "actions under /start", proc)
        proc.stdin.write(f"/subtask {new_task}\n")
        proc.stdin.flush()
        wait_for(lambda: any(new_task in str(r.get("task")) for r in read_jsonl(chunks)), "a new chunk", proc)
        proc.stdin.write("/stop\n")
        proc.stdin.close()
        assert proc.wait(timeout=60) == 0, proc.stdout.read()[-6000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    records = read_jsonl(chunks)
    drops = [i for i, r in enumerate(records) if r.get("event") == "drop"]
    assert drops, records
    assert records[drops[0]]["queued_after"] == 0, records[drops[0]]
    before, after = records[: drops[0]], [r for r in records[drops[0] :] if "event" not in r]
    assert before and all("pick up the black bowl" in str(r["task"]) for r in before if "event" not in r)
    assert after and new_task in str(after[0]["task"]), after[:2]
