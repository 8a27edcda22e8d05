"""`lerobot-rollout` end to end on the fake robot `simvla_fake` (tests/plugins): the real console script
runs a tiny SimVLA checkpoint whose features are the ones rollout builds from the robot, with sync
inference and with Real-Time Chunking. The robot logs every action it receives; the plugin's probe logs every
predict_action_chunk call (SIMVLA_FAKE_CHUNK_LOG)."""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import BIN, make_config

from lerobot_policy_simvla import SimVLAPolicy, make_simvla_pre_post_processors

PLUGINS = Path(__file__).parent / "plugins"
FPS, DURATION = 20, 3.0  # 60 control ticks
BOUND_S = 150  # the whole lerobot-rollout process, imports and policy loading included
ACTION_MEAN, ACTION_STD = 1.0, 0.01  # delivered actions land near 1.0: rollout ran the postprocessor
EXECUTION_HORIZON = 8


def fake_robot(tmp_path: Path):
    if str(PLUGINS) not in sys.path:
        sys.path.insert(0, str(PLUGINS))
    from lerobot_robot_simvla_fake import SimVLAFakeRobot, SimVLAFakeRobotConfig

    return SimVLAFakeRobot(SimVLAFakeRobotConfig(calibration_dir=tmp_path / "calibration"))


@pytest.fixture(scope="module")
def robot_checkpoint(tiny_smolvlm, tmp_path_factory):
    """A SimVLA whose input/output features are what lerobot-rollout derives from simvla_fake."""
    tmp = tmp_path_factory.mktemp("rollout_ckpt")
    robot = fake_robot(tmp)  # puts tests/plugins on sys.path
    from lerobot_robot_simvla_fake import policy_features

    inputs, outputs = policy_features(robot)
    action_dim = len(robot.action_features)
    config = make_config(tiny_smolvlm, input_features=inputs, output_features=outputs)
    assert config.input_features["observation.images.front"].shape == (3, 48, 64)
    assert config.input_features["observation.state"].shape == (8,) and action_dim == 8
    stats = {
        "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
        "action": {
            "mean": torch.full((action_dim,), ACTION_MEAN),
            "std": torch.full((action_dim,), ACTION_STD),
        },
    }
    torch.manual_seed(0)
    policy = SimVLAPolicy(config).eval()
    path = tmp / "pretrained_model"
    policy.save_pretrained(path)
    for pipeline in make_simvla_pre_post_processors(policy.config, stats):
        pipeline.save_pretrained(path)
    return path, list(robot.action_features), policy.config


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def run_rollout(checkpoint: Path, tmp_path: Path, *flags: str):
    actions, chunks = tmp_path / "actions.jsonl", tmp_path / "chunks.jsonl"
    pythonpath = os.pathsep.join(p for p in (str(PLUGINS), os.environ.get("PYTHONPATH")) if p)
    start = time.monotonic()
    proc = subprocess.run(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=base",  # no dataset, nothing recorded or pushed
            "--robot.type=simvla_fake",
            f"--robot.action_log={actions}",
            f"--robot.calibration_dir={tmp_path / 'calibration'}",
            f"--policy.path={checkpoint}",
            "--task=pick up the black bowl",
            f"--fps={FPS}",
            f"--duration={DURATION}",
            "--play_sounds=false",
            "--return_to_initial_position=false",  # its 3 s of interpolated actions would also be logged
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=BOUND_S,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": pythonpath, "SIMVLA_FAKE_CHUNK_LOG": str(chunks)},
    )
    elapsed = time.monotonic() - start
    log = f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    assert proc.returncode == 0, f"lerobot-rollout failed ({proc.returncode}) after {elapsed:.0f} s:\n{log}"
    assert "Duration limit reached" in proc.stderr, log
    assert "Traceback" not in proc.stderr and "RTC inference error" not in proc.stderr, log
    return read_jsonl(actions), read_jsonl(chunks), log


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
