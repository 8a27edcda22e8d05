"""Record scripted LIBERO demos (libero_spatial task 0) into a local LeRobot v3 dataset.

The rollouts go through LeRobot's own LIBERO env and env processors, the path `lerobot-eval`
takes, so the stored frames are exactly what a policy sees at eval time: images flipped by
`LiberoProcessorStep`, the 8-d `observation.state` and LeRobot's task string. Failed episodes are
dropped, so every stored episode is a success.

    python -m lerobot_policy_simvla.dataset_tools.libero.record --root DIR --episodes 3
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .offline import prepare_offline_libero

SUITE, TASK_ID = "libero_spatial", 0
DEFAULT_REPO_ID = "local/libero_spatial_t0_scripted"
IMAGE_KEYS = ("observation.images.image", "observation.images.image2")


@dataclass
class EpisodeResult:
    attempt: int
    init_state: int  # index into the task's LIBERO init states
    frames: int
    success: bool
    seconds: float


def dataset_features(height: int, width: int, video: bool = True) -> dict:
    image = {
        "dtype": "video" if video else "image",
        "shape": (height, width, 3),
        "names": ["height", "width", "channels"],
    }
    return {
        IMAGE_KEYS[0]: image,
        IMAGE_KEYS[1]: dict(image),
        "observation.state": {
            "dtype": "float32",
            "shape": (8,),
            "names": [
                "eef_x",
                "eef_y",
                "eef_z",
                "eef_ax",
                "eef_ay",
                "eef_az",
                "gripper_left",
                "gripper_right",
            ],
        },
        "action": {
            "dtype": "float32",
            "shape": (7,),
            "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
        },
    }


def record_demos(
    root: str | Path,
    episodes: int,
    *,
    height: int = 256,
    width: int = 256,
    repo_id: str = DEFAULT_REPO_ID,
    max_failures: int = 2,
    video: bool = True,
    first_init_state: int = 0,
) -> list[EpisodeResult]:
    """Write `episodes` successful expert demos to a new dataset at `root`; returns every attempt.

    Attempt k starts from LIBERO init state first_init_state + k (lerobot-eval's episode i uses init
    state i, so first_init_state >= the number of eval episodes keeps the eval starts unseen).
    `video=False` stores PNG frames: bigger on disk, but far cheaper to read at random during training
    than AV1 video on a CPU. Raises RuntimeError after more than `max_failures`
    failed attempts (the dataset then holds the successes recorded so far).
    """
    root = Path(root)
    if root.exists():
        raise FileExistsError(
            f"{root} already exists: pass a new --root (LeRobotDataset.create needs a new folder)"
        )
    prepare_offline_libero()
    # Imported here: these pull in torch, LIBERO and MuJoCo, and need the set-up above first.
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.configs import LiberoEnv
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    from .expert import PickPlaceExpert

    cfg = LiberoEnv(task=SUITE, task_ids=[TASK_ID], observation_height=height, observation_width=width)
    env = make_env(cfg, n_envs=1, use_async_envs=False)[SUITE][TASK_ID]
    env_preprocessor, _ = make_env_pre_post_processors(cfg, policy_cfg=None)
    gym_env = env.envs[0].unwrapped
    task = gym_env.task_description
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=cfg.fps,
        features=dataset_features(height, width, video),
        root=root,
        robot_type="panda",
    )
    max_steps = gym_env._max_episode_steps
    gym_env.init_state_id = first_init_state

    def frame_from(obs) -> dict:
        batch = preprocess_observation(obs)
        batch["task"] = [task]
        batch = env_preprocessor(batch)
        frame = {
            key: (batch[key][0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() for key in IMAGE_KEYS
        }
        frame["observation.state"] = batch["observation.state"][0].numpy().astype(np.float32)
        frame["task"] = task
        return frame

    expert = PickPlaceExpert()
    results: list[EpisodeResult] = []
    try:
        while sum(r.success for r in results) < episodes:
            start = time.monotonic()
            init_state = gym_env.init_state_id  # the reset below uses it, then advances it
            obs, _ = env.reset(seed=[len(results)])
            expert.reset()
            success, frames = False, 0
            for _ in range(max_steps):
                frame = frame_from(obs)
                action = expert(gym_env._env.env)
                dataset.add_frame({**frame, "action": action})
                obs, _, terminated, truncated, info = env.step(action[None])
                frames += 1
                success = bool(info["is_success"][0])
                if terminated[0] or truncated[0]:
                    break
            if success:
                dataset.save_episode()
            else:
                dataset.clear_episode_buffer()
            results.append(EpisodeResult(len(results), init_state, frames, success, time.monotonic() - start))
            kept = sum(r.success for r in results)
            r = results[-1]
            print(
                f"[record] attempt {r.attempt} (init state {r.init_state}): "
                f"{'success' if success else 'FAILED'} "
                f"in {r.frames} steps, {r.seconds:.1f}s, expert phase '{expert.phase}' "
                f"-> {kept}/{episodes} kept",
                flush=True,
            )
            failures = len(results) - kept
            if failures > max_failures:
                raise RuntimeError(
                    f"the scripted expert failed {failures} times (more than max_failures={max_failures}); "
                    f"{kept} episodes kept in {root}"
                )
    finally:
        dataset.finalize()
        env.close()
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, type=Path, help="new dataset folder")
    parser.add_argument("--episodes", required=True, type=int, help="successful episodes to record")
    parser.add_argument("--height", type=int, default=256, help="camera height in pixels")
    parser.add_argument("--width", type=int, default=256, help="camera width in pixels")
    parser.add_argument("--repo-id", default=DEFAULT_REPO_ID, help="dataset repo_id stored in its metadata")
    parser.add_argument("--max-failures", type=int, default=2, help="give up after more failed attempts")
    parser.add_argument("--images", action="store_true", help="store PNG frames instead of AV1 video")
    parser.add_argument(
        "--first-init-state", type=int, default=0, help="LIBERO init state of the first attempt"
    )
    args = parser.parse_args(argv)
    start = time.monotonic()
    results = record_demos(
        args.root,
        args.episodes,
        height=args.height,
        width=args.width,
        repo_id=args.repo_id,
        max_failures=args.max_failures,
        video=not args.images,
        first_init_state=args.first_init_state,
    )
    print(
        f"[record] {sum(r.success for r in results)} episodes in {args.root} "
        f"({time.monotonic() - start:.0f}s total)"
    )


if __name__ == "__main__":
    main()
