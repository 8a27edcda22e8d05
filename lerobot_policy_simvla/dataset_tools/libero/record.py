"""Record scripted LIBERO demos (libero_spatial tasks, task 0 by default) into a local LeRobot v3 dataset.

The rollouts go through LeRobot's own LIBERO env and env processors, the path `lerobot-eval`
takes, so the stored frames are exactly what a policy sees at eval time: images flipped by
`LiberoProcessorStep`, the 8-d `observation.state` and LeRobot's task string. Failed episodes are
dropped, so every stored episode is a success; `--report` writes every attempt (the expert's own
success rate per task).

    python -m lerobot_policy_simvla.dataset_tools.libero.record --root DIR --episodes 3
    python -m lerobot_policy_simvla.dataset_tools.libero.record --root DIR --episodes 10 --tasks 0,1,2,3
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .offline import prepare_offline_libero

SUITE = "libero_spatial"
DEFAULT_REPO_ID = "local/libero_spatial_t0_scripted"
IMAGE_KEYS = ("observation.images.image", "observation.images.image2")


@dataclass
class EpisodeResult:
    task_id: int
    attempt: int  # per task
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
    task_ids: tuple[int, ...] = (0,),
    height: int = 256,
    width: int = 256,
    repo_id: str = DEFAULT_REPO_ID,
    max_failures: int = 2,
    video: bool = True,
    first_init_state: int = 0,
    max_steps: int | None = None,
) -> list[EpisodeResult]:
    """Write `episodes` successful expert demos per task of `task_ids` to a new dataset at `root`; returns
    every attempt.

    Attempt k of a task starts from its LIBERO init state first_init_state + k (lerobot-eval's episode i
    uses init state i, so first_init_state >= the number of eval episodes keeps the eval starts unseen).
    `video=False` stores PNG frames: bigger on disk, but far cheaper to read at random during training
    than AV1 video on a CPU. Raises RuntimeError after more than `max_failures` failed attempts on one
    task (the dataset then holds the successes recorded so far). An attempt lasts at most `max_steps`
    (default: the env's episode length).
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

    cfg = LiberoEnv(task=SUITE, task_ids=list(task_ids), observation_height=height, observation_width=width)
    envs = make_env(cfg, n_envs=1, use_async_envs=False)[SUITE]
    env_preprocessor, _ = make_env_pre_post_processors(cfg, policy_cfg=None)
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=cfg.fps,
        features=dataset_features(height, width, video),
        root=root,
        robot_type="panda",
    )

    def frame_from(obs, task: str) -> dict:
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
        for task_id in task_ids:
            env = envs[task_id]
            gym_env = env.envs[0].unwrapped
            task, steps = gym_env.task_description, max_steps or gym_env._max_episode_steps
            gym_env.init_state_id = first_init_state
            attempts: list[EpisodeResult] = []
            while sum(r.success for r in attempts) < episodes:
                start = time.monotonic()
                init_state = gym_env.init_state_id  # the reset below uses it, then advances it
                obs, _ = env.reset(seed=[len(attempts)])
                expert.reset()
                success, frames = False, 0
                for _ in range(steps):
                    frame = frame_from(obs, task)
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
                r = EpisodeResult(
                    task_id, len(attempts), init_state, frames, success, time.monotonic() - start
                )
                attempts.append(r)
                kept = sum(a.success for a in attempts)
                print(
                    f"[record] task {task_id} attempt {r.attempt} (init state {r.init_state}): "
                    f"{'success' if success else 'FAILED'} "
                    f"in {r.frames} steps, {r.seconds:.1f}s, expert phase '{expert.phase}' "
                    f"-> {kept}/{episodes} kept",
                    flush=True,
                )
                failures = len(attempts) - kept
                if failures > max_failures:
                    raise RuntimeError(
                        f"the scripted expert failed {failures} times on task {task_id} (more than "
                        f"max_failures={max_failures}); {sum(r.success for r in results) + kept} "
                        f"episodes kept in {root}"
                    )
            results += attempts
    finally:
        dataset.finalize()
        for env in envs.values():
            env.close()
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, type=Path, help="new dataset folder")
    parser.add_argument("--episodes", required=True, type=int, help="successful episodes to record per task")
    parser.add_argument("--tasks", default="0", help=f"comma-separated {SUITE} task ids")
    parser.add_argument("--height", type=int, default=256, help="camera height in pixels")
    parser.add_argument("--width", type=int, default=256, help="camera width in pixels")
    parser.add_argument("--repo-id", default=DEFAULT_REPO_ID, help="dataset repo_id stored in its metadata")
    parser.add_argument(
        "--max-failures", type=int, default=2, help="give up after more failed attempts on one task"
    )
    parser.add_argument("--max-steps", type=int, help="cap on an attempt's steps (default: the env's)")
    parser.add_argument("--report", type=Path, help="write every attempt to this JSON file")
    parser.add_argument("--images", action="store_true", help="store PNG frames instead of AV1 video")
    parser.add_argument(
        "--first-init-state", type=int, default=0, help="LIBERO init state of the first attempt"
    )
    args = parser.parse_args(argv)
    start = time.monotonic()
    results = record_demos(
        args.root,
        args.episodes,
        task_ids=tuple(int(t) for t in args.tasks.split(",")),
        height=args.height,
        width=args.width,
        repo_id=args.repo_id,
        max_failures=args.max_failures,
        video=not args.images,
        first_init_state=args.first_init_state,
        max_steps=args.max_steps,
    )
    if args.report:
        args.report.write_text(json.dumps([asdict(r) for r in results], indent=1))
    print(
        f"[record] {sum(r.success for r in results)} episodes in {args.root} "
        f"({time.monotonic() - start:.0f}s total)"
    )


if __name__ == "__main__":
    main()
