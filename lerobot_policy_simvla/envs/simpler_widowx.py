"""LeRobot env type `simpler_widowx`: SimplerEnv's four Bridge (WidowX) tasks, as ported to ManiSkill3 3.0.1.

    lerobot-eval --policy.path=CKPT --env.type=simpler_widowx --env.task=PutCarrotOnPlateInScene-v1 \
        --eval.n_episodes=24 --eval.batch_size=1 --seed=0 --output_dir=OUT

Tasks (comma-separate several; each is its own group in eval_info.json): PutSpoonOnTableClothInScene-v1,
PutCarrotOnPlateInScene-v1, StackGreenCubeOnYellowCubeBakedTexInScene-v1 (24 layouts each) and
PutEggplantInBasketScene-v1 (64 layouts). docs/simpler_env.md has the set-up (ManiSkill3, rendering without
a GPU, assets) and the training recipe.

The env speaks the convention of the LeRobot-format BridgeData V2 (`IPEC-COMMUNITY/bridge_orig_lerobot`), so
a policy trained there runs without a rename map:
- `observation.images.image_0`: the 3rd-view camera (640 x 480) resized to 256 x 256, Bridge's frame size in
  the Open X-Embodiment release the dataset comes from (`--env.observation_height/width`; antialiased
  Lanczos, no crop);
- `observation.state` (8): end-effector x, y, z, roll, pitch, yaw in the robot base frame, a zero pad, and
  the gripper opening in [0, 1] (1 = open). Bridge's robot code reports the orientation relative to the
  gripper pointing straight down (a 90 degree pitch), so that offset is taken out here too;
- `task`: the task's own instruction (`get_language_instruction()`), e.g. "put carrot on plate";
- actions (7): xyz delta (m), roll/pitch/yaw delta (rad), gripper in [0, 1] with 1 = open.
  `bridge_to_maniskill_action` converts them for ManiSkill3's
  `arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos`: the same rotation R = Rz(yaw) Ry(pitch) Rx(roll)
  (what the original SimplerEnv applied) re-expressed in the Euler convention ManiSkill3 reads,
  R = Rx(a) Ry(b) Rz(c), and the gripper thresholded at 0.5 to +1 (open) / -1 (close).

Scoring is SimplerEnv's (`--env.success_mode=final_step`, the default): every episode runs to the step limit
(60; 120 for the eggplant), termination on success is ignored, and the episode counts as a success when the
task's own `info["success"]` holds at the final step. Episode i of a run uses layout `episode_id = seed + i`
(lerobot-eval's seeds), so `--seed=0 --eval.n_episodes=24` is SimplerEnv's full set for the 24-layout tasks.
`--env.success_mode=any_step` is LeRobot's usual reading instead: success at any step, which ends the episode.
Either way the reward of a step is 1.0 while `info["success"]` holds, so eval_info's `avg_max_reward` is the
any-step success rate and `pc_success` the scored one.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .vulkan import use_local_vulkan

logger = logging.getLogger(__name__)

TASK_STEPS = {  # SimplerEnv's step limits (ManiSkill3's registrations agree)
    "PutSpoonOnTableClothInScene-v1": 60,
    "PutCarrotOnPlateInScene-v1": 60,
    "StackGreenCubeOnYellowCubeBakedTexInScene-v1": 60,
    "PutEggplantInBasketScene-v1": 120,
}
CONTROL_MODE = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
SIM_CAMERA = "3rd_view_camera"
EE_LINK = "ee_gripper_link"
MANISKILL_VERSION = "3.0.1"
SUCCESS_MODES = ("final_step", "any_step")
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "pad", "gripper")
ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
# The gripper-down orientation Bridge's robot code measures roll/pitch/yaw from: a +90 degree pitch.
BRIDGE_DEFAULT_ROTATION = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
# What ManiSkill3 needs under $MS_ASSET_DIR/data for these tasks (else it downloads them: internet).
ASSET_SUBDIRS = ("robots/widowx", "tasks/bridge_v2_real2sim_dataset")


def refuse_absolute_pose_policy() -> None:
    """A converted SimVLA 2.0 Bridge or Fractal checkpoint (`absolute_pose_actions`) predicts end-effector
    poses (their targets), which this env's delta controller would read as deltas: lerobot-eval's
    `--policy.path` (a local checkpoint; LeRobot builds the env before the policy) is refused here."""
    from ..compat import lerobot_cli_arg

    config = Path(lerobot_cli_arg("policy.path") or "/nonexistent") / "config.json"
    if config.is_file() and json.loads(config.read_text()).get("absolute_pose_actions"):
        raise ValueError(
            f"{config.parent} predicts end-effector poses (a converted SimVLA 2.0 Bridge or Fractal "
            "checkpoint), but simpler_widowx takes delta actions: run it with the authors' own SimplerEnv "
            "clients (evaluation/bridge/bridge_client.py of LUOyk1999/SimVLA2), not here"
        )


# --- rotations (numpy, batched over leading dims) ------------------------------------------------------
def _axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    rows = {
        0: ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        1: ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        2: ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def euler_sxyz_to_matrix(rpy) -> np.ndarray:
    """Roll, pitch, yaw about the fixed x, y, z axes: R = Rz(yaw) Ry(pitch) Rx(roll) (transforms3d 'sxyz',
    Bridge's and the original SimplerEnv's convention)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    return _axis_rotation(2, rpy[..., 2]) @ _axis_rotation(1, rpy[..., 1]) @ _axis_rotation(0, rpy[..., 0])


def matrix_to_euler_sxyz(m) -> np.ndarray:
    """Inverse of `euler_sxyz_to_matrix` (pitch in [-pi/2, pi/2])."""
    m = np.asarray(m, dtype=np.float64)
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    pitch = np.arctan2(-m[..., 2, 0], np.hypot(m[..., 0, 0], m[..., 1, 0]))
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_xyz_intrinsic_to_matrix(abc) -> np.ndarray:
    """ManiSkill3's `euler_angles_to_matrix(angles, "XYZ")`: R = Rx(a) Ry(b) Rz(c)."""
    abc = np.asarray(abc, dtype=np.float64)
    return _axis_rotation(0, abc[..., 0]) @ _axis_rotation(1, abc[..., 1]) @ _axis_rotation(2, abc[..., 2])


def matrix_to_euler_xyz_intrinsic(m) -> np.ndarray:
    """Inverse of `euler_xyz_intrinsic_to_matrix` (b in [-pi/2, pi/2])."""
    m = np.asarray(m, dtype=np.float64)
    a = np.arctan2(-m[..., 1, 2], m[..., 2, 2])
    b = np.arctan2(m[..., 0, 2], np.hypot(m[..., 0, 0], m[..., 0, 1]))
    c = np.arctan2(-m[..., 0, 1], m[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def quat_wxyz_to_matrix(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


# --- the two conventions -------------------------------------------------------------------------------
def bridge_to_maniskill_action(action, gripper_threshold: float = 0.5) -> np.ndarray:
    """A Bridge action (..., 7) = [dx, dy, dz, droll, dpitch, dyaw, gripper in [0, 1], 1 = open] as
    ManiSkill3's `arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos` action [dx, dy, dz, a, b, c, ±1].

    Translation passes through (metres, robot base frame). The rotation delta R = Rz(yaw) Ry(pitch) Rx(roll)
    is re-expressed as ManiSkill3's angles (a, b, c) with Rx(a) Ry(b) Rz(c) = R, so the controller applies the
    same rotation (left-multiplied in the base frame, about the gripper). The gripper is absolute: +1 opens
    it when the value is above `gripper_threshold`, -1 closes it.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape[-1] != 7:
        raise ValueError(f"a Bridge action has 7 values {ACTION_NAMES}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"non-finite action {a}")
    out = np.empty(a.shape, dtype=np.float32)
    out[..., :3] = a[..., :3]
    out[..., 3:6] = matrix_to_euler_xyz_intrinsic(euler_sxyz_to_matrix(a[..., 3:6]))
    out[..., 6] = np.where(a[..., 6] > gripper_threshold, 1.0, -1.0)
    return out


def bridge_state(ee_pos, ee_quat_wxyz, gripper_opening: float) -> np.ndarray:
    """The 8-d Bridge proprio [x, y, z, roll, pitch, yaw, pad = 0, gripper] from the end effector's pose in
    the robot base frame (quaternion w, x, y, z) and the gripper opening in [0, 1]; roll/pitch/yaw ('sxyz')
    are measured from Bridge's gripper-down orientation."""
    rot = quat_wxyz_to_matrix(ee_quat_wxyz) @ BRIDGE_DEFAULT_ROTATION.T
    return np.concatenate(
        [np.asarray(ee_pos, dtype=np.float64), matrix_to_euler_sxyz(rot), [0.0, float(gripper_opening)]]
    ).astype(np.float32)


# --- ManiSkill set-up ----------------------------------------------------------------------------------
def prepare_maniskill(asset_dir: str | None = None):
    """Set ManiSkill's environment (asset folder, no interactive download prompt, the local Vulkan driver)
    before its first import, then import it: returns the `mani_skill` module."""
    if asset_dir is not None:
        os.environ["MS_ASSET_DIR"] = str(asset_dir)
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")  # lerobot-eval cannot answer a prompt
    use_local_vulkan()
    try:
        import mani_skill
        import mani_skill.envs  # noqa: F401  registers the Bridge tasks with gymnasium
    except ImportError as e:
        raise ImportError(
            f"--env.type=simpler_widowx needs ManiSkill3: pip install -e '.[simpler]' "
            f"(mani-skill=={MANISKILL_VERSION}); see docs/simpler_env.md"
        ) from e
    if mani_skill.__version__ != MANISKILL_VERSION:
        logger.warning(
            "simpler_widowx was written for mani-skill %s, found %s",
            MANISKILL_VERSION,
            mani_skill.__version__,
        )
    if asset_dir is not None and Path(mani_skill.ASSET_DIR) != Path(asset_dir) / "data":
        raise RuntimeError(
            f"ManiSkill was imported before --env.asset_dir={asset_dir} could apply (it uses "
            f"{mani_skill.ASSET_DIR}); set MS_ASSET_DIR={asset_dir} in the environment instead"
        )
    missing = [d for d in ASSET_SUBDIRS if not (Path(mani_skill.ASSET_DIR) / d).is_dir()]
    if missing:
        logger.warning(
            "ManiSkill assets %s are not under %s: ManiSkill will download them (needs internet). Offline, "
            "point MS_ASSET_DIR (or --env.asset_dir) at a filled asset folder.",
            missing,
            mani_skill.ASSET_DIR,
        )
    return mani_skill


class SimplerWidowXEnv(gym.Env):
    """One ManiSkill3 Bridge task (CPU simulation, one scene) in the Bridge dataset's conventions."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}  # Bridge and ManiSkill's control rate: 5 Hz

    def __init__(
        self,
        task: str,
        *,
        episode_length: int | None = None,
        observation_height: int = 256,
        observation_width: int = 256,
        camera_name: str = "image_0",
        success_mode: str = "final_step",
        gripper_threshold: float = 0.5,
        sim_backend: str = "cpu",
        render_backend: str = "cpu",
        asset_dir: str | None = None,
    ):
        if task not in TASK_STEPS:
            raise ValueError(f"unknown simpler_widowx task {task!r}; choose from {list(TASK_STEPS)}")
        if success_mode not in SUCCESS_MODES:
            raise ValueError(f"success_mode must be one of {SUCCESS_MODES}, got {success_mode!r}")
        prepare_maniskill(asset_dir)
        self.task_id, self.success_mode, self.gripper_threshold = task, success_mode, gripper_threshold
        self.camera_name = camera_name
        self._size = (observation_height, observation_width)
        self._max_episode_steps = int(episode_length or TASK_STEPS[task])  # lerobot-eval reads this
        self.render_mode = "rgb_array"
        self._env = gym.make(
            task,
            obs_mode="rgb+segmentation",  # the only mode these tasks support (green-screened real photo)
            control_mode=CONTROL_MODE,
            num_envs=1,
            sim_backend=sim_backend,
            render_backend=render_backend,
        )
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {camera_name: gym.spaces.Box(0, 255, (*self._size, 3), dtype=np.uint8)}
                ),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), dtype=np.float32),
            }
        )
        bound = np.array([1, 1, 1, np.pi / 2, np.pi / 2, np.pi / 2, 1], dtype=np.float32)
        low = -bound.copy()
        low[6] = 0.0
        self.action_space = gym.spaces.Box(low, bound, dtype=np.float32)
        robot = self.maniskill_env.agent.robot
        names = [j.name for j in robot.get_active_joints()]
        self._finger_idx = [names.index(n) for n in self.maniskill_env.agent.gripper_joint_names]
        self._instruction = str(self.maniskill_env.get_language_instruction()[0])
        self._frame = np.zeros((480, 640, 3), dtype=np.uint8)
        self._t, self._next_episode_id, self.episode_id = 0, 0, None

    # lerobot-eval reads these through `env.call(...)`.
    @property
    def task_description(self) -> str:
        return self._instruction

    @property
    def task(self) -> str:
        return self._instruction

    @property
    def maniskill_env(self):
        """The unwrapped ManiSkill3 task (objects in `.objs`, robot in `.agent`)."""
        return self._env.unwrapped

    def _observation(self, obs: dict) -> dict:
        frame = obs["sensor_data"][SIM_CAMERA]["rgb"][0].cpu().numpy()
        self._frame = frame
        if frame.shape[:2] != self._size:
            from PIL import Image

            height, width = self._size
            frame = np.asarray(Image.fromarray(frame).resize((width, height), Image.Resampling.LANCZOS))
        return {"pixels": {self.camera_name: frame}, "agent_pos": self.state()}

    def _ee_in_base(self):
        """The end effector's pose in the robot base frame (a ManiSkill Pose, batch of one scene)."""
        robot = self.maniskill_env.agent.robot
        return robot.pose.inv() * robot.links_map[EE_LINK].pose

    def state(self) -> np.ndarray:
        """The Bridge proprio of the current sim state (see `bridge_state`)."""
        robot, ee = self.maniskill_env.agent.robot, self._ee_in_base()
        qpos = robot.get_qpos()[0].cpu().numpy()[self._finger_idx]
        limits = robot.get_qlimits()[0].cpu().numpy()[self._finger_idx]
        opening = np.clip((qpos - limits[:, 0]) / (limits[:, 1] - limits[:, 0]), 0.0, 1.0).mean()
        return bridge_state(ee.p[0].cpu().numpy(), ee.q[0].cpu().numpy(), opening)

    def ee_pose_in_base(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation matrix) of the end effector in the robot base frame."""
        ee = self._ee_in_base()
        return ee.p[0].cpu().numpy().astype(np.float64), quat_wxyz_to_matrix(ee.q[0].cpu().numpy())

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "episode_id" in options:
            episode_id = int(options["episode_id"])
        elif seed is not None:
            episode_id = int(seed)  # SimplerEnv: episode i of a run is seed + i (lerobot-eval's seeds)
        else:
            episode_id = self._next_episode_id
        self.episode_id, self._next_episode_id = episode_id, episode_id + 1
        obs, _ = self._env.reset(seed=episode_id, options={"episode_id": episode_id})
        self._t = 0
        self._instruction = str(self.maniskill_env.get_language_instruction()[0])
        return self._observation(obs), {"is_success": False, "success": False, "episode_id": episode_id}

    def step(self, action):
        obs, _, _, _, info = self._env.step(bridge_to_maniskill_action(action, self.gripper_threshold))
        self._t += 1
        success = bool(info["success"].reshape(-1)[0])
        last = self._t >= self._max_episode_steps
        if self.success_mode == "final_step":  # SimplerEnv: ignore termination, score the last step
            terminated, is_success = False, success and last
        else:  # LeRobot's usual reading: success at any step, which ends the episode
            terminated, is_success = success, success
        info = {"is_success": is_success, "success": success, "episode_id": self.episode_id}
        return self._observation(obs), float(success), terminated, last and not terminated, info

    def render(self) -> np.ndarray:
        """The camera's last full-resolution frame (lerobot-eval writes these into its videos)."""
        return self._frame

    def close(self):
        self._env.close()


@EnvConfig.register_subclass("simpler_widowx")
@dataclass
class SimplerWidowXEnvConfig(EnvConfig):
    """`task`: one or more ManiSkill3 Bridge task ids, comma-separated (see TASK_STEPS)."""

    task: str = "PutCarrotOnPlateInScene-v1"
    fps: int = 5
    episode_length: int | None = None  # None: SimplerEnv's limit (60; 120 for the eggplant)
    observation_height: int = 256  # Bridge's frame size in Open X-Embodiment (bridge_orig_lerobot's source)
    observation_width: int = 256
    camera_name: str = "image_0"  # -> observation.images.image_0, bridge_orig_lerobot's 3rd-view camera
    success_mode: str = "final_step"  # SimplerEnv's scoring; "any_step": LeRobot's usual reading
    gripper_threshold: float = 0.5  # gripper action above this: open (+1), else close (-1)
    asset_dir: str | None = None  # MS_ASSET_DIR for ManiSkill (default: $MS_ASSET_DIR or ~/.maniskill)
    sim_backend: str = "cpu"
    render_backend: str = "cpu"  # "gpu" on a machine with one
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(ACTION_NAMES),))}
    )
    features_map: dict[str, str] = field(default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE})

    def __post_init__(self):
        unknown = [t for t in self.tasks if t not in TASK_STEPS]
        if unknown or not self.tasks:
            raise ValueError(
                f"--env.task for simpler_widowx takes ManiSkill3 Bridge tasks ({', '.join(TASK_STEPS)}), "
                f"comma-separated; got {self.task!r}"
            )
        if self.success_mode not in SUCCESS_MODES:
            raise ValueError(f"--env.success_mode must be one of {SUCCESS_MODES}, got {self.success_mode!r}")
        if self.observation_height <= 0 or self.observation_width <= 0:
            raise ValueError("--env.observation_height/width must be positive")
        if self.episode_length is not None and self.episode_length <= 0:
            raise ValueError(f"--env.episode_length must be positive, got {self.episode_length}")
        camera = f"pixels/{self.camera_name}"
        self.features[camera] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
        )
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_NAMES),))
        self.features_map[camera] = f"{OBS_IMAGES}.{self.camera_name}"

    @property
    def tasks(self) -> list[str]:
        return [t.strip() for t in str(self.task).split(",") if t.strip()]

    @property
    def gym_kwargs(self) -> dict:
        """The keyword arguments of every `SimplerWidowXEnv` (besides its task)."""
        return {
            "episode_length": self.episode_length,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "camera_name": self.camera_name,
            "success_mode": self.success_mode,
            "gripper_threshold": self.gripper_threshold,
            "sim_backend": self.sim_backend,
            "render_backend": self.render_backend,
            "asset_dir": self.asset_dir,
        }

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{task: {0: SyncVectorEnv of n_envs scenes}}. Always in this process: ManiSkill's CPU simulation
        holds one scene per env, and on a CPU the renderer shares the cores anyway."""
        refuse_absolute_pose_policy()
        if "mani_skill" not in sys.modules:
            prepare_maniskill(self.asset_dir)  # fail here, with the install hint, before building anything
        if use_async_envs and n_envs > 1:
            logger.info("simpler_widowx: %d envs run in one process (SyncVectorEnv), not async", n_envs)
        from lerobot.envs.utils import freeze_after_episode_end

        return {
            task: {
                0: gym.vector.SyncVectorEnv(
                    [freeze_after_episode_end(partial(SimplerWidowXEnv, task, **self.gym_kwargs))] * n_envs
                )
            }
            for task in self.tasks
        }
