from dataclasses import dataclass, field
from pathlib import Path

from lerobot.robots.config import RobotConfig


@RobotConfig.register_subclass("simvla_fake")
@dataclass(kw_only=True)
class SimVLAFakeRobotConfig(RobotConfig):
    """`camera_names`: one (camera_height, camera_width, 3) uint8 image each, as observation.images.<name>.
    `num_joints` joints `joint_{i}.pos` plus `gripper.pos`, observed and commanded (position control: a
    commanded position, clipped to ±joint_limit, is the next reading). `action_log`: where each received
    action is appended as a JSON line {"t": time.monotonic(), "action": {key: value}}; None: not logged."""

    camera_names: list[str] = field(default_factory=lambda: ["front", "wrist"])
    camera_height: int = 48
    camera_width: int = 64
    num_joints: int = 7
    joint_limit: float = 3.14
    action_log: Path | None = None
    seed: int = 0
