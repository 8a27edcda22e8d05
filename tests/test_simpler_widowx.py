"""`--env.type=simpler_widowx`: SimplerEnv's Bridge (WidowX) tasks in ManiSkill3, and the WidowX / Google
Robot presets. The conversions are checked numerically; the simulator tests use the real ManiSkill3 scenes,
the real `lerobot-train` and the real `lerobot-eval`.

The simulator tests need mani-skill (`pip install -e '.[simpler]'`), a Vulkan device (a GPU driver, or
`bash scripts/setup_vulkan.sh`) and a ManiSkill asset folder for the Bridge tasks: `$SIMVLA_SIMPLER_ASSETS`,
else `<repo>/../shared/simpler_assets`. Without one of them they skip, naming what is missing;
SIMVLA_REQUIRE_SIMPLER=1 (CI) turns those skips into failures. About 75 s on 2 (shared) CPU cores.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, tiny_policy_flags, train_two_steps

from lerobot_policy_simvla.envs.simpler_widowx import (
    ACTION_NAMES,
    STATE_NAMES,
    TASK_STEPS,
    SimplerWidowXEnvConfig,
    bridge_state,
    bridge_to_maniskill_action,
    euler_sxyz_to_matrix,
    euler_xyz_intrinsic_to_matrix,
    matrix_to_euler_sxyz,
    quat_wxyz_to_matrix,
)
from lerobot_policy_simvla.tools.presets import preset_path

REPO = Path(__file__).resolve().parents[1]
CARROT = "PutCarrotOnPlateInScene-v1"
HOLD = np.array([0, 0, 0, 0, 0, 0, 1.0])  # no motion, gripper open


# --- what the simulator tests need -----------------------------------------------------------------------
def asset_dir() -> Path:
    return Path(os.environ.get("SIMVLA_SIMPLER_ASSETS") or REPO.parent / "shared" / "simpler_assets")


@functools.cache
def simpler_missing() -> str | None:
    if find_spec("mani_skill") is None:  # not imported: MS_ASSET_DIR must be set before that
        return "mani-skill is not installed (pip install -e '.[simpler]')"
    if not (asset_dir() / "data").is_dir():
        return f"no ManiSkill asset folder at {asset_dir()} (set SIMVLA_SIMPLER_ASSETS to one)"
    probe = (
        "from lerobot_policy_simvla.envs.vulkan import use_local_vulkan; use_local_vulkan(); "
        "import sapien; sapien.render.RenderSystem()"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return f"no Vulkan device for SAPIEN ({tail}); run `bash scripts/setup_vulkan.sh`"
    return None


@pytest.fixture(scope="module")
def simpler():
    reason = simpler_missing()
    if reason and os.environ.get("SIMVLA_REQUIRE_SIMPLER") == "1":
        pytest.fail(f"SIMVLA_REQUIRE_SIMPLER=1 but {reason}")
    if reason:
        pytest.skip(reason)
    return asset_dir()


def _vector_env(assets: Path, **overrides):
    cfg = SimplerWidowXEnvConfig(task=CARROT, asset_dir=str(assets), **overrides)
    envs = cfg.create_envs(n_envs=1)
    assert list(envs) == [CARROT] and list(envs[CARROT]) == [0]
    return envs[CARROT][0]


@pytest.fixture(scope="module")
def final_env(simpler):
    """SimplerEnv scoring (the default), 6-step episodes."""
    vec = _vector_env(simpler, episode_length=6)
    yield vec
    vec.close()


@pytest.fixture(scope="module")
def any_step_env(simpler):
    vec = _vector_env(simpler, episode_length=6, success_mode="any_step")
    yield vec
    vec.close()


# --- conversions, numerically (no simulator) ---------------------------------------------------------------
def test_action_conversion_numbers():
    out = bridge_to_maniskill_action([0.01, -0.02, 0.03, 0.1, -0.2, 0.3, 1.0])
    assert out.dtype == np.float32 and out.shape == (7,)
    np.testing.assert_allclose(out[:3], [0.01, -0.02, 0.03], atol=1e-7)  # metres, base frame: unchanged
    # Rz(0.3) Ry(-0.2) Rx(0.1) = Rx(a) Ry(b) Rz(c) with (a, b, c) from transforms3d's
    # mat2euler(euler2mat(0.1, -0.2, 0.3, "sxyz"), "rxyz"), an independent implementation.
    np.testing.assert_allclose(out[3:6], [0.15642, -0.160027, 0.32261], atol=1e-5)
    assert out[6] == 1.0
    # one axis at a time, the two conventions agree
    for axis in range(3):
        rot = np.zeros(3)
        rot[axis] = 0.4
        np.testing.assert_allclose(bridge_to_maniskill_action(np.r_[0, 0, 0, rot, 0])[3:6], rot, atol=1e-6)
    # the gripper is absolute: above 0.5 (Bridge: 1 = open) -> +1 (ManiSkill: open), else -1
    grip = bridge_to_maniskill_action(np.array([[0, 0, 0, 0, 0, 0, g] for g in (0.0, 0.5, 0.51, 1.0)]))
    assert grip.shape == (4, 7) and grip[:, 6].tolist() == [-1.0, -1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="7 values"):
        bridge_to_maniskill_action(np.zeros(6))


def test_rotation_is_the_same_after_conversion():
    rng = np.random.default_rng(0)
    rpy = rng.uniform(-0.5, 0.5, size=(64, 3))
    actions = np.concatenate([np.zeros((64, 3)), rpy, np.ones((64, 1))], axis=1)
    abc = bridge_to_maniskill_action(actions)[:, 3:6]
    bridge = euler_sxyz_to_matrix(rpy)
    np.testing.assert_allclose(euler_xyz_intrinsic_to_matrix(abc), bridge, atol=1e-6)
    # passing the numbers through unchanged would rotate differently (at second order in the angles)
    assert np.abs(euler_xyz_intrinsic_to_matrix(rpy) - bridge).max() > 0.05
    np.testing.assert_allclose(matrix_to_euler_sxyz(bridge), rpy, atol=1e-9)
    if find_spec("transforms3d") is not None:  # ships with mani-skill
        from transforms3d.euler import euler2mat

        np.testing.assert_allclose(bridge[5], euler2mat(*rpy[5], "sxyz"), atol=1e-12)
        np.testing.assert_allclose(
            euler_xyz_intrinsic_to_matrix(abc[5]), euler2mat(*abc[5], "rxyz"), atol=1e-6
        )
    # ManiSkill3's own reading of the angles is checked in the simulator (test_known_deltas_move_the_
    # end_effector): importing mani_skill here would fix its asset folder before those tests can set it.


def test_bridge_state_numbers():
    # Bridge measures roll/pitch/yaw from the gripper pointing down: a +90 degree pitch about the base y axis
    down = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])  # (w, x, y, z)
    state = bridge_state([0.3, -0.01, 0.12], down, 0.75)
    assert state.dtype == np.float32 and state.shape == (len(STATE_NAMES),)
    np.testing.assert_allclose(state, [0.3, -0.01, 0.12, 0, 0, 0, 0, 0.75], atol=1e-6)
    # a 0.2 rad yaw of the gripper-down pose about the base z axis reads as yaw 0.2
    yawed = euler_sxyz_to_matrix([0, 0, 0.2]) @ quat_wxyz_to_matrix(down)
    w = np.sqrt(1 + np.trace(yawed)) / 2
    quat = [w, (yawed[2, 1] - yawed[1, 2]) / (4 * w), (yawed[0, 2] - yawed[2, 0]) / (4 * w)]
    quat.append((yawed[1, 0] - yawed[0, 1]) / (4 * w))
    np.testing.assert_allclose(bridge_state([0, 0, 0], quat, 1.0)[3:6], [0, 0, 0.2], atol=1e-6)


def test_config_features_match_bridge_orig_lerobot():
    from lerobot.envs.utils import env_to_policy_features

    features = env_to_policy_features(SimplerWidowXEnvConfig())
    assert {k: tuple(v.shape) for k, v in features.items()} == {
        "action": (7,),
        "observation.images.image_0": (3, 256, 256),
        "observation.state": (8,),
    }
    cfg = SimplerWidowXEnvConfig(task=f"{CARROT}, PutEggplantInBasketScene-v1", observation_height=224)
    assert cfg.tasks == [CARROT, "PutEggplantInBasketScene-v1"] and cfg.type == "simpler_widowx"
    assert cfg.features["pixels/image_0"].shape == (224, 256, 3)
    with pytest.raises(ValueError, match="ManiSkill3 Bridge tasks"):
        SimplerWidowXEnvConfig(task="GoogleRobotPickCokeCan-v1")
    with pytest.raises(ValueError, match="success_mode"):
        SimplerWidowXEnvConfig(success_mode="first_step")
    assert TASK_STEPS[CARROT] == 60 and TASK_STEPS["PutEggplantInBasketScene-v1"] == 120


@pytest.mark.parametrize(
    "preset, repo_id, camera, steps",
    [
        ("simvla_widowx.json", "IPEC-COMMUNITY/bridge_orig_lerobot", "observation.images.image_0", 50_000),
        (
            "simvla_google_robot.json",
            "IPEC-COMMUNITY/fractal20220817_data_lerobot",
            "observation.images.image",
            150_000,
        ),
    ],
)
def test_table7_presets_parse_as_lerobot_train_reads_them(preset, repo_id, camera, steps, tmp_path):
    """`lerobot-train --config_path=$(simvla-preset <name>)` parses with TrainPipelineConfig.from_pretrained,
    then `validate()`, which also builds the optimizer and scheduler presets. (`--policy.type=simvla` is
    registered: this module imports lerobot_policy_simvla, as lerobot-train's plugin discovery does.)"""
    from lerobot.configs.train import TrainPipelineConfig

    cfg = TrainPipelineConfig.from_pretrained(
        preset_path(preset), cli_args=[f"--output_dir={tmp_path / 'o'}"]
    )
    cfg.validate()
    policy = cfg.policy
    assert cfg.dataset.repo_id == repo_id and cfg.batch_size == 80 and cfg.steps == steps  # 80 x 4 GPUs = 320
    assert policy.head_dims == (1024, 24, 16)  # large
    assert policy.chunk_size == 30 and policy.camera_keys == [camera] and policy.image_size == 384
    assert policy.vlm_lr_multiplier == 0.1 and policy.dtype == "bfloat16"
    assert cfg.optimizer.type == "adamw" and cfg.optimizer.lr == 1e-4 and cfg.optimizer.weight_decay == 0.0
    assert tuple(cfg.optimizer.betas) == (0.9, 0.95)
    assert cfg.scheduler is None and policy.scheduler_warmup_steps == 0  # no warm-up, no schedule


# --- in the simulator ---------------------------------------------------------------------------------------
def _inner(vec):
    return vec.envs[0].unwrapped  # SimplerWidowXEnv under lerobot's FreezeAfterEpisodeEnd


def _reset(vec, seed: int):
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION

    return vec.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})


def _place_carrot(env, on_plate: bool, home=None):
    from mani_skill.utils.structs.pose import Pose

    task = env.maniskill_env
    carrot, plate = task.objs[task.source_obj_name], task.objs[task.target_obj_name]
    if on_plate:
        p = plate.pose.p.clone()
        p[:, 2] += 0.03  # just above the plate: it lands on it in the next control step
        carrot.set_pose(Pose.create_from_pq(p=p, q=carrot.pose.q))
    else:
        carrot.set_pose(home)


def _run(vec, events: dict) -> tuple[bool, int, list[bool]]:
    """One rollout scored as lerobot-eval's `rollout` scores it (success at a step comes from
    `info["is_success"]`, or `info["final_info"]` under same-step autoreset; the episode counts as a success
    if any step up to its first done has one). `events[t]` runs before step t (1-based).
    Returns (score, steps until done, the task's raw `success` per step)."""
    env = _inner(vec)
    _reset(vec, 0)
    from mani_skill.utils.structs.pose import Pose

    start = env.maniskill_env.objs[env.maniskill_env.source_obj_name].pose
    home = Pose.create_from_pq(p=start.p.clone(), q=start.q.clone())
    successes, raw = [], []
    for t in range(1, env._max_episode_steps + 1):
        if t in events:
            _place_carrot(env, events[t], home)
        _, _, terminated, truncated, info = vec.step(HOLD[None])
        assert "final_info" not in info  # next-step autoreset: the step's own info
        successes.append(bool(info["is_success"][0]))
        raw.append(bool(info["success"][0]))
        if terminated[0] or truncated[0]:
            return any(successes), t, raw
    raise AssertionError("the episode did not end at its step limit")


def test_final_step_scoring(final_env):
    # on the plate from step 2 to the end: scored at the last step only, no early termination
    score, steps, raw = _run(final_env, {2: True})
    assert raw == [False, True, True, True, True, True]
    assert score and steps == 6
    # on the plate at steps 2-3, then back home: an any-step reading would count it, SimplerEnv does not
    score, steps, raw = _run(final_env, {2: True, 4: False})
    assert raw == [False, True, True, False, False, False]
    assert not score and steps == 6


def test_any_step_option(any_step_env):
    score, steps, raw = _run(any_step_env, {2: True, 4: False})
    assert score and steps == 2 and raw == [False, True]  # success ends the episode
    score, steps, _ = _run(any_step_env, {})
    assert not score and steps == 6


def test_episode_id_is_the_seed(final_env):
    env = _inner(final_env)

    def layout(seed):
        _, info = _reset(final_env, seed)
        assert info["episode_id"][0] == seed
        task = env.maniskill_env
        return np.concatenate([task.objs[n].pose.raw_pose[0].numpy() for n in task.obj_names])

    # 24 layouts (12 positions x 2 orientations): ids 0 and 24 are the same layout, 1 is another one
    first = layout(0)
    assert np.abs(layout(1) - first).max() > 0.01
    np.testing.assert_allclose(layout(24), first, atol=1e-4)


def _angle(r1, r2) -> float:
    """The angle (rad) of the rotation between two rotation matrices."""
    return float(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1, 1)))


def test_known_deltas_move_the_end_effector(final_env):
    env = _inner(final_env)
    obs, _ = _reset(final_env, 0)
    arm = env.maniskill_env.agent.controller.controllers["arm"]
    p0, r0 = env.ee_pose_in_base()
    np.testing.assert_allclose(obs["agent_pos"][0][:3], p0, atol=1e-5)
    # +2 cm along the base x axis, twice, then hold: the gripper ends 4 cm further out
    for action in [np.r_[0.02, 0, 0, 0, 0, 0, 1.0]] * 2 + [HOLD] * 2:
        obs, *_ = final_env.step(action[None])
    p1, r1 = env.ee_pose_in_base()
    np.testing.assert_allclose(p1 - p0, [0.04, 0, 0], atol=0.006)
    np.testing.assert_allclose(obs["agent_pos"][0][:3], p1, atol=1e-5)
    # a roll/pitch/yaw delta: the controller's target turns by exactly Bridge's R = Rz Ry Rx, and the
    # gripper follows
    _reset(final_env, 0)
    final_env.step(HOLD[None])
    _, r_start = env.ee_pose_in_base()
    target_before = quat_wxyz_to_matrix(arm.get_state()["target_pose"][0, 3:].numpy())
    rpy = np.array([0.1, 0.15, -0.2])
    final_env.step(np.r_[0, 0, 0, rpy, 1.0][None])
    target_after = quat_wxyz_to_matrix(arm.get_state()["target_pose"][0, 3:].numpy())
    np.testing.assert_allclose(target_after, euler_sxyz_to_matrix(rpy) @ target_before, atol=1e-5)
    for _ in range(3):
        obs, *_ = final_env.step(HOLD[None])
    _, r_end = env.ee_pose_in_base()
    assert _angle(r_end, euler_sxyz_to_matrix(rpy) @ r_start) < 0.02  # rad, of a 0.27 rad turn
    # the gripper: 0 closes it (state -> 0), 1 opens it again
    assert obs["agent_pos"][0][7] > 0.95
    _reset(final_env, 0)
    for _ in range(3):
        obs, *_ = final_env.step(np.r_[0, 0, 0, 0, 0, 0, 0.0][None])
    assert obs["agent_pos"][0][7] < 0.2


# --- train on a Bridge-schema dataset, evaluate with the real lerobot-eval ---------------------------------
def write_bridge_dataset(root: Path, episodes: int = 3, length: int = 12, size: int = 64) -> Path:
    """bridge_orig_lerobot's schema (camera image_0, 8-d state, 7-d action, the task string), small and random
    (actions of Bridge's magnitude, so the trained policy's moves stay in the workspace)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.images.image_0": {
            "dtype": "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (8,), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (7,), "names": list(ACTION_NAMES)},
    }
    ds = LeRobotDataset.create(
        repo_id="local/bridge_tiny", fps=5, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(0)
    rest = np.array([0.29, 0.0, 0.13, 0.0, 0.06, 0.0, 0.0, 1.0], dtype=np.float32)
    for _ in range(episodes):
        for t in range(length):
            state = rest + rng.normal(0, 0.01, 8).astype(np.float32) * (np.arange(8) != 6)
            action = np.r_[rng.normal(0, 0.005, 3), rng.normal(0, 0.02, 3), float(t < length // 2)]
            ds.add_frame(
                {
                    "observation.images.image_0": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                    "observation.state": state,
                    "action": action.astype(np.float32),
                    "task": "put carrot on plate",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def test_train_on_bridge_schema_and_lerobot_eval(simpler, tiny_smolvlm, tmp_path):
    """The WidowX preset (tiny backbone and head) through the real lerobot-train, then the real lerobot-eval
    on the carrot task: 2 episodes in 2 envs at once, seeds 0 and 1, each run to the 60-step limit."""
    dataset = write_bridge_dataset(tmp_path / "bridge")
    ckpt = train_two_steps(
        tmp_path / "run",
        f"--config_path={preset_path('widowx')}",
        "--dataset.repo_id=local/bridge_tiny",
        f"--dataset.root={dataset}",
        *tiny_policy_flags(tiny_smolvlm),
    )
    config = json.loads((ckpt / "config.json").read_text())
    assert config["chunk_size"] == 30 and config["camera_keys"] == ["observation.images.image_0"]

    out = tmp_path / "eval"
    run_cli(
        "lerobot-eval",
        f"--policy.path={ckpt}",
        "--env.type=simpler_widowx",
        f"--env.task={CARROT}",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--seed=0",
        f"--output_dir={out}",
        env={"MS_ASSET_DIR": str(simpler)},  # offline: ManiSkill finds everything there
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert list(info["per_group"]) == [CARROT]
    episodes = info["per_task"][0]["metrics"]
    assert len(episodes["successes"]) == 2 and info["overall"]["n_episodes"] == 2
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    videos = episodes["video_paths"]
    assert len(videos) == 2
    import av

    with av.open(videos[0]) as video:
        frames = sum(1 for _ in video.decode(video=0))
    # lerobot-eval writes the frames up to the first done step (its 0-based index + 1): done at step 60
    assert frames == TASK_STEPS[CARROT]


def test_simvla2_trained_by_lerobot_train_runs_one_widowx_episode(
    simpler, tiny_siglip, tiny_wordpiece, tmp_path
):
    """SimVLA 2.0's WidowX preset (tiny tower, tokenizer and head) through lerobot-train, then one episode."""
    from conftest import tiny_simvla2_flags

    dataset = write_bridge_dataset(tmp_path / "bridge")
    ckpt = train_two_steps(
        tmp_path / "run",
        f"--config_path={preset_path('simvla2_widowx')}",
        "--dataset.repo_id=local/bridge_tiny",
        f"--dataset.root={dataset}",
        *tiny_simvla2_flags(tiny_siglip, tiny_wordpiece)[1:],  # the preset gives the type
    )
    assert json.loads((ckpt / "config.json").read_text())["type"] == "simvla2"
    out = tmp_path / "eval"
    run_cli(
        "lerobot-eval",
        f"--policy.path={ckpt}",
        "--env.type=simpler_widowx",
        f"--env.task={CARROT}",
        "--env.episode_length=10",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
        env={"MS_ASSET_DIR": str(simpler)},
    )
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 1


def test_an_absolute_pose_checkpoint_is_refused(tmp_path, monkeypatch):
    """A converted SimVLA 2.0 Bridge (or Fractal) checkpoint predicts poses: refused before any scene."""
    (tmp_path / "config.json").write_text(json.dumps({"type": "simvla2", "absolute_pose_actions": True}))
    monkeypatch.setattr(
        sys, "argv", ["lerobot-eval", f"--policy.path={tmp_path}", "--env.type=simpler_widowx"]
    )
    with pytest.raises(ValueError, match="predicts end-effector poses"):
        SimplerWidowXEnvConfig().create_envs(1)
