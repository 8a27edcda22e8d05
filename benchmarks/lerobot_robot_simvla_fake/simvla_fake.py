import json
import time

import numpy as np
from lerobot.robots.robot import Robot

from .config_simvla_fake import SimVLAFakeRobotConfig


class SimVLAFakeRobot(Robot):
    """What make_robot_from_config finds for SimVLAFakeRobotConfig (the config's name without "Config",
    exported by the config's package)."""

    config_class = SimVLAFakeRobotConfig
    name = "simvla_fake"

    def __init__(self, config: SimVLAFakeRobotConfig):
        super().__init__(config)
        self.config = config
        self.joints = [f"joint_{i}.pos" for i in range(config.num_joints)] + ["gripper.pos"]
        self._rng = np.random.default_rng(config.seed)
        self._position = dict.fromkeys(self.joints, 0.0)
        self._log = None
        self._connected = False
        self.actions_received = 0

    @property
    def observation_features(self) -> dict:
        camera = (self.config.camera_height, self.config.camera_width, 3)
        return dict.fromkeys(self.joints, float) | dict.fromkeys(self.config.camera_names, camera)

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.joints, float)

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise RuntimeError(f"{self} is already connected")
        if self.config.action_log is not None:
            self.config.action_log.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.config.action_log, "a")  # noqa: SIM115 (closed in disconnect)
        self._connected = True
        self.configure()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        if not self._connected:
            raise RuntimeError(f"{self} is not connected")
        obs = {k: v + float(self._rng.normal(scale=1e-3)) for k, v in self._position.items()}  # sensor noise
        shape = (self.config.camera_height, self.config.camera_width, 3)
        for cam in self.config.camera_names:
            obs[cam] = self._rng.integers(0, 256, shape, dtype=np.uint8)
        return obs

    def send_action(self, action: dict) -> dict:
        if not self._connected:
            raise RuntimeError(f"{self} is not connected")
        unknown = set(action) - set(self.joints)
        if unknown:
            raise ValueError(f"{self} has no joints {sorted(unknown)}; it has {self.joints}")
        sent = {k: float(v) for k, v in action.items()}
        if self._log is not None:
            self._log.write(json.dumps({"t": time.monotonic(), "action": sent}) + "\n")
            self._log.flush()
        self.actions_received += 1
        limit = self.config.joint_limit
        for k, v in sent.items():
            if np.isfinite(v):
                self._position[k] = min(max(v, -limit), limit)
        return sent

    def disconnect(self) -> None:
        if not self._connected:
            raise RuntimeError(f"{self} is not connected")
        if self._log is not None:
            self._log.close()
            self._log = None
        self._connected = False


def policy_features(robot: SimVLAFakeRobot) -> tuple[dict, dict]:
    """(input, output) policy features as lerobot-rollout derives them from the robot (rollout/context.py:
    hw_to_dataset_features + build_dataset_frame): cameras as observation.images.<name> (3, H, W), the `.pos`
    joints as observation.state, the action features as action."""
    from lerobot.utils.feature_utils import dataset_to_policy_features, hw_to_dataset_features

    observation = {
        k: v for k, v in robot.observation_features.items() if isinstance(v, tuple) or k.endswith(".pos")
    }
    features = dataset_to_policy_features(
        hw_to_dataset_features(observation, "observation")
        | hw_to_dataset_features(robot.action_features, "action")
    )
    return {k: v for k, v in features.items() if k != "action"}, {"action": features["action"]}
