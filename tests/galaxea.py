"""The Galaxea Open-World Dataset schema: default key lists and a tiny synthetic writer.

The LeRobot release of Galaxea stores state and actions as many per-part keys
(`observation.state.left_arm`, `action.left_gripper`, ...). LeRobot 0.6.1 only chunks
`action` and drops other `action.*` keys, so training goes through `keys.merge_dataset`
with the key lists below. `write_synthetic_galaxea` writes a few short episodes with
exactly the release's feature names and shapes (small images) so the merge, training and
replay paths can be tested without the 720x1280 original.
"""

from pathlib import Path

import numpy as np

# State keys a policy conditions on: arm joints, torso joints and grippers, in schema order.
GALAXEA_STATE_KEYS = (
    "observation.state.left_arm",
    "observation.state.right_arm",
    "observation.state.torso",
    "observation.state.left_gripper",
    "observation.state.right_gripper",
)
# Every action key of the release, in schema order (26 dims once merged).
GALAXEA_ACTION_KEYS = (
    "action.left_arm",
    "action.right_arm",
    "action.left_gripper",
    "action.right_gripper",
    "action.torso.velocities",
    "action.chassis.velocities",
)

GALAXEA_CAMERAS = ("head_rgb", "head_right_rgb", "left_wrist_rgb", "right_wrist_rgb")
GALAXEA_FPS = 15

# (key, dim) of every float feature of the release, in schema order.
GALAXEA_STATE_SHAPES = {
    "observation.state.left_arm": 6,
    "observation.state.left_arm.velocities": 6,
    "observation.state.right_arm": 6,
    "observation.state.right_arm.velocities": 6,
    "observation.state.chassis": 3,
    "observation.state.chassis.velocities": 3,
    "observation.state.chassis.imu": 10,
    "observation.state.torso": 4,
    "observation.state.torso.velocities": 4,
    "observation.state.left_gripper": 1,
    "observation.state.right_gripper": 1,
    "observation.state.left_ee_pose": 7,
    "observation.state.right_ee_pose": 7,
}
GALAXEA_ACTION_SHAPES = {
    "action.left_arm": 6,
    "action.right_arm": 6,
    "action.left_gripper": 1,
    "action.right_gripper": 1,
    "action.torso.velocities": 6,
    "action.chassis.velocities": 6,
}
GRIPPER_KEYS = (
    "observation.state.left_gripper",
    "observation.state.right_gripper",
    "action.left_gripper",
    "action.right_gripper",
)

SYNTHETIC_TASKS = (
    "把玩偶放进盒子@store the dolls in the box",
    "把杯子放到托盘上@put the cup on the tray",
)


def galaxea_features(height: int, width: int, use_videos: bool = True) -> dict:
    """LeRobotDataset.create features with the Galaxea keys and shapes (images at height x width)."""
    visual = "video" if use_videos else "image"
    features = {
        f"observation.images.{cam}": {
            "dtype": visual,
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        for cam in GALAXEA_CAMERAS
    }
    for key, dim in {**GALAXEA_STATE_SHAPES, **GALAXEA_ACTION_SHAPES}.items():
        features[key] = {"dtype": "float32", "shape": (dim,), "names": None}
    return features


def _random_walk(rng: np.random.Generator, n: int, dim: int, scale: float) -> np.ndarray:
    return np.cumsum(rng.normal(0.0, scale, size=(n, dim)), axis=0) + rng.normal(0.0, 1.0, size=(1, dim))


def write_synthetic_galaxea(
    root: str | Path,
    repo_id: str = "synthetic/galaxea",
    episode_lengths: tuple[int, ...] = (12, 9, 10),
    height: int = 32,
    width: int = 40,
    use_videos: bool = True,
    seed: int = 0,
):
    """Write a small dataset with the Galaxea schema at `root` and return it (finalized).

    Values are random walks (grippers in 0..100 like the release), so every frame's state
    is distinct: tests can look a frame up by its state.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=GALAXEA_FPS,
        features=galaxea_features(height, width, use_videos),
        root=root,
        robot_type="galaxea_r1_lite",
        use_videos=use_videos,
    )
    for ep, length in enumerate(episode_lengths):
        series = {
            key: _random_walk(rng, length, dim, 0.05)
            for key, dim in {**GALAXEA_STATE_SHAPES, **GALAXEA_ACTION_SHAPES}.items()
        }
        for key in GRIPPER_KEYS:
            series[key] = rng.uniform(0.0, 100.0, size=(length, 1))
        # A moving gradient so the videos are not constant.
        base = np.linspace(0, 255, width, dtype=np.float32)[None, :, None]
        for t in range(length):
            frame = {key: values[t].astype(np.float32) for key, values in series.items()}
            for i, cam in enumerate(GALAXEA_CAMERAS):
                img = (base + 20 * t + 50 * i) % 256
                frame[f"observation.images.{cam}"] = np.broadcast_to(img, (height, width, 3)).astype(np.uint8)
            frame["task"] = SYNTHETIC_TASKS[ep % len(SYNTHETIC_TASKS)]
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return dataset
