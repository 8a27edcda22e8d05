"""`--env.type=dataset_replay`: score a policy on held-out episodes of any LeRobot dataset.

There is no simulator for Galaxea-style data, so evaluation is open-loop: each step serves the
recorded frame (every camera, every `observation.*` float feature, the task string) and compares
the policy's action with the recorded one. The policy's actions never change what it sees next.

One lerobot-eval task per episode (`task_id` = episode index), ending at the episode's last
frame. lerobot-eval keeps only rewards and successes in `eval_info.json`, so:
  * the reward of step t is `-mse_t / T` (mse over all action dims, episode length T), so each
    episode's `sum_reward` is minus its action MSE, and `avg_sum_reward` minus the mean over
    episodes; there is no success criterion (`pc_success` stays 0);
  * per-key MSE and L1 (keys from the merged feature names when the dataset was merged by
    `simvla-merge-keys`, else the single `action`) go to `replay_metrics.json` next to
    `eval_info.json` (or `--env.metrics_path`). Adding them to `eval_info.json` itself would need
    a patched lerobot: `eval_policy` rebuilds its per-episode records from rewards and successes
    only and never reads the env's `info`.
Errors are in the dataset's action units (after the policy's unnormalizer).

    lerobot-eval --policy.path=CKPT --env.type=dataset_replay --env.root=DIR --env.episodes='[3,4]' \
        --eval.n_episodes=1 --eval.batch_size=1 --output_dir=OUT

`--eval.n_episodes` is the number of rollouts per recorded episode: more than 1 only re-samples a
stochastic policy on the same frames.
"""

import json
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline, RenameObservationsProcessorStep
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE, OBS_STR

from ..action_layout import read_layouts, split
from ..dataset_tools.merge_keys import FLOAT_DTYPES

logger = logging.getLogger(__name__)

METRICS_FILE = "replay_metrics.json"


def observation_keys(meta) -> tuple[dict[str, str], dict[str, str]]:
    """Map dataset keys to the raw env keys that lerobot's `preprocess_observation` turns back into them.

    Returns ({camera key: name under obs["pixels"]}, {float key: raw obs key}). `preprocess_observation`
    maps pixels[name] -> `observation.images.<name>`, `agent_pos` -> `observation.state`,
    `environment_state` -> `observation.environment_state` and any other key k -> `observation.<k>`.
    """
    cameras = {}
    for key in meta.camera_keys:
        if key in meta.depth_keys:
            logger.warning(
                "dataset_replay skips depth camera %s: lerobot-eval only accepts uint8 images.", key
            )
            continue
        prefix = OBS_IMAGES + "."
        cameras[key] = key[len(prefix) :] if key.startswith(prefix) else key[len(OBS_STR) + 1 :]
    states = {}
    for key, ft in meta.features.items():
        if key.startswith(OBS_STR + ".") and key not in meta.camera_keys and ft["dtype"] in FLOAT_DTYPES:
            if key == OBS_STATE:
                states[key] = "agent_pos"
            elif key == OBS_ENV_STATE:
                states[key] = "environment_state"
            else:
                states[key] = key[len(OBS_STR) + 1 :]
    names = list(cameras.values())
    clashes = {n for n in names if names.count(n) > 1}
    if clashes:
        raise ValueError(
            f"Cameras {[k for k, n in cameras.items() if n in clashes]} map to the same env name."
        )
    return cameras, states


def camera_rename_map(cameras: dict[str, str]) -> dict[str, str]:
    """Keys `preprocess_observation` produces for cameras not named `observation.images.*`, renamed back."""
    return {f"{OBS_IMAGES}.{name}": key for key, name in cameras.items() if key != f"{OBS_IMAGES}.{name}"}


def _hwc_shape(ft: dict) -> tuple[int, int, int]:
    shape, names = tuple(ft["shape"]), ft.get("names") or []
    if names and str(names[0]).startswith("channel"):
        return shape[1], shape[2], shape[0]
    return shape


class ReplayReport:
    """Per-key errors of every finished replay, rewritten to a JSON file after each episode."""

    def __init__(self, path: Path | None, layout: list[tuple[str, int]], repo_id: str, root: str):
        self.path, self.layout = path, layout
        self.header = {"repo_id": repo_id, "root": root, "action_layout": [list(kd) for kd in layout]}
        self.rollouts: list[dict] = []
        self._lock = threading.Lock()  # lerobot-eval may run tasks in threads (--env.max_parallel_tasks)

    def add(self, episode_index: int, task: str, sq_err: np.ndarray, abs_err: np.ndarray) -> None:
        """Record one replay from its (T, D) squared and absolute errors."""
        record = {"episode_index": episode_index, "task": task, "n_steps": int(sq_err.shape[0])}
        for name, err in (("mse", sq_err), ("l1", abs_err)):
            record[name] = {ACTION: float(err.mean())}
            for key, part in split(err, self.layout).items():
                record[name][key] = float(part.mean())
        with self._lock:
            self.rollouts.append(record)
            summary = self.summary()
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.path.write_text(json.dumps(summary, indent=2, ensure_ascii=False))
        logger.info("dataset_replay episode %d: mse %s", episode_index, record["mse"])

    def summary(self) -> dict:
        """Header, every rollout, and the mean over rollouts (each episode weighs the same, as in
        eval_info)."""
        keys = list(self.rollouts[0]["mse"]) if self.rollouts else []
        aggregated = {"n_rollouts": len(self.rollouts)}
        for name in ("mse", "l1"):
            aggregated[name] = {k: float(np.mean([r[name][k] for r in self.rollouts])) for k in keys}
        return {**self.header, "aggregated": aggregated, "per_rollout": self.rollouts}


class DatasetReplayEnv(gym.Env):
    """Serves one recorded episode frame by frame and scores the actions it is given."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, meta, episode_index: int, report: ReplayReport):
        self.repo_id, self.root = meta.repo_id, meta.root
        self.episode_index, self.report = episode_index, report
        self.metadata = {**self.metadata, "render_fps": meta.fps}
        self.render_mode = "rgb_array"
        self._cameras, self._states = observation_keys(meta)
        episode = meta.episodes[episode_index]
        self._max_episode_steps = int(episode["length"])
        self._task = episode["tasks"][0]
        self._state_shapes = {key: tuple(meta.features[key]["shape"]) for key in self._states}
        spaces = {
            raw: gym.spaces.Box(-np.inf, np.inf, self._state_shapes[key], np.float32)
            for key, raw in self._states.items()
        }
        if self._cameras:
            spaces["pixels"] = gym.spaces.Dict(
                {
                    name: gym.spaces.Box(0, 255, _hwc_shape(meta.features[key]), np.uint8)
                    for key, name in self._cameras.items()
                }
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self._action_dim = int(meta.features[ACTION]["shape"][0])
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (self._action_dim,), np.float32)
        self._dataset = None  # opened at the first reset, so building all tasks' envs stays cheap
        self._t = 0
        self._obs = None

    # lerobot-eval reads these through `env.call(...)`.
    @property
    def task_description(self) -> str:
        return self._task

    @property
    def task(self) -> str:
        return self._task

    def _open(self) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._dataset = LeRobotDataset(
            self.repo_id, root=self.root, episodes=[self.episode_index], return_uint8=True
        )
        actions = self._dataset.hf_dataset.with_format("numpy")[ACTION]
        self._actions = np.asarray(actions, dtype=np.float64).reshape(-1, self._action_dim)
        if len(self._actions) != self._max_episode_steps:
            raise ValueError(
                f"Episode {self.episode_index} has {len(self._actions)} frames in data/ but length "
                f"{self._max_episode_steps} in meta/episodes; the dataset is inconsistent."
            )

    def _observation(self, t: int) -> dict:
        item = self._dataset[t]
        if int(item["frame_index"]) != t:
            raise RuntimeError(
                f"Frame {t} of episode {self.episode_index} came back as frame {item['frame_index']}."
            )
        obs = {
            raw: item[key].numpy().astype(np.float32).reshape(self._state_shapes[key])
            for key, raw in self._states.items()
        }
        if self._cameras:
            obs["pixels"] = {name: self._to_hwc_uint8(item[key]) for key, name in self._cameras.items()}
        self._task = item["task"]
        return obs

    @staticmethod
    def _to_hwc_uint8(image) -> np.ndarray:
        if image.is_floating_point():  # parquet-stored images decode to float [0, 1], even with return_uint8
            image = (image * 255).round().clamp(0, 255).to(torch.uint8)
        return image.permute(1, 2, 0).contiguous().numpy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self._dataset is None:
            self._open()
        self._t = 0
        self._sq_err, self._abs_err = [], []
        self._obs = self._observation(0)
        return self._obs, {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape[0] != self._action_dim:
            raise ValueError(
                f"The policy returned {action.shape[0]} action dims; "
                f"the dataset's 'action' has {self._action_dim}."
            )
        err = action - self._actions[self._t]
        self._sq_err.append(err**2)
        self._abs_err.append(np.abs(err))
        reward = -float(np.mean(err**2)) / self._max_episode_steps
        self._t += 1
        terminated = self._t >= self._max_episode_steps
        if terminated:
            self.report.add(self.episode_index, self._task, np.stack(self._sq_err), np.stack(self._abs_err))
        else:
            self._obs = self._observation(self._t)
        return self._obs, reward, terminated, False, {}

    def close(self):
        self._dataset = None  # lerobot-eval closes each task's envs when the task is done

    def render(self) -> np.ndarray:
        """The first camera's current frame (lerobot-eval writes these into its eval videos)."""
        if self._obs is not None and "pixels" in self._obs:
            return next(iter(self._obs["pixels"].values()))
        return np.zeros((64, 64, 3), dtype=np.uint8)


@EnvConfig.register_subclass("dataset_replay")
@dataclass
class DatasetReplayEnvConfig(EnvConfig):
    """Replay `episodes` of the dataset at `root` (or `repo_id` in the local LeRobot cache)."""

    repo_id: str | None = None
    root: str | None = None
    episodes: list[int] = field(default_factory=list)
    # Default: <--output_dir>/replay_metrics.json, next to eval_info.json. lerobot-eval does not pass
    # its output_dir to the env, so it is read from the command line; without either, metrics are only logged.
    metrics_path: str | None = None

    def __post_init__(self):
        if self.repo_id is None and self.root is None:
            raise ValueError(
                "dataset_replay needs the dataset: pass --env.root=DIR (and/or --env.repo_id=ID)."
            )
        if self.repo_id is None:
            self.repo_id = f"local/{Path(self.root).name}"
        meta = self._meta()
        if ACTION not in meta.features:
            per_key = sorted(k for k in meta.features if k.startswith(ACTION + "."))
            raise ValueError(
                f"Dataset {self.repo_id} has no '{ACTION}' feature (per-key actions: {per_key}). "
                "Merge them first: "
                "simvla-merge-keys --src ... --dst ... "
                "--state-keys ... --action-keys ..."
            )
        if not self.episodes:
            raise ValueError(
                f"Pass the held-out episodes to replay, e.g. --env.episodes='[0,1]' "
                f"(the dataset has {meta.total_episodes})."
            )
        bad = [e for e in self.episodes if not 0 <= e < meta.total_episodes]
        if bad:
            raise ValueError(f"Episodes {bad} are not in {self.repo_id} (it has {meta.total_episodes}).")
        self.fps = meta.fps
        cameras, states = observation_keys(meta)
        self.features = {ACTION: PolicyFeature(FeatureType.ACTION, tuple(meta.features[ACTION]["shape"]))}
        self.features_map = {ACTION: ACTION}
        rename = self._camera_rename = camera_rename_map(cameras)
        for key, name in cameras.items():
            self.features[f"pixels/{name}"] = PolicyFeature(
                FeatureType.VISUAL, _hwc_shape(meta.features[key])
            )
            self.features_map[f"pixels/{name}"] = rename.get(f"{OBS_IMAGES}.{name}", f"{OBS_IMAGES}.{name}")
        for key, raw in states.items():
            kind = FeatureType.ENV if key == OBS_ENV_STATE else FeatureType.STATE
            self.features[raw] = PolicyFeature(kind, tuple(meta.features[key]["shape"]))
            self.features_map[raw] = key

    @property
    def gym_kwargs(self) -> dict:
        return {}

    def _metrics_file(self) -> Path | None:
        if self.metrics_path:
            return Path(self.metrics_path)
        from ..compat import lerobot_cli_arg

        output_dir = lerobot_cli_arg("output_dir")
        if output_dir:
            return Path(output_dir) / METRICS_FILE
        logger.warning(
            "dataset_replay: no --output_dir or --env.metrics_path, so per-key metrics are only logged."
        )
        return None

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """One task per episode. Always synchronous: replay does no simulation, and every sub-env must
        report into the same in-process `ReplayReport`."""
        meta = self._meta()
        layout = read_layouts(meta.features) or {}
        action_dim = self.features[ACTION].shape[0]
        entry = layout.get(ACTION, [(ACTION, action_dim)])
        if sum(dim for _, dim in entry) != action_dim:
            raise ValueError(
                f"the dataset's action layout covers {entry}, but 'action' has {action_dim} dims."
            )
        report = ReplayReport(self._metrics_file(), entry, self.repo_id, str(meta.root))

        def make(ep: int):
            return lambda: DatasetReplayEnv(meta, ep, report)

        return {
            self.type: {
                ep: gym.vector.SyncVectorEnv([make(ep) for _ in range(n_envs)]) for ep in self.episodes
            }
        }

    def get_env_processors(self):
        """Renames cameras that are not `observation.images.*` back to their dataset keys."""
        rename = self._camera_rename
        steps = [RenameObservationsProcessorStep(rename_map=rename)] if rename else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])

    def _meta(self):
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        return LeRobotDatasetMetadata(self.repo_id, root=self.root)
