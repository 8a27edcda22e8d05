"""`--env.type=dataset_replay` in process and through a real lerobot-eval subprocess.

The test policy `replay_echo` (tests/plugins) looks the served `observation.state` up in the
dataset and returns that frame's recorded action, so a zero MSE proves the env served every
frame with its own action; in `zeros` mode the MSE must equal the mean square of the recorded
actions, computed here independently from the (unmerged) source parquet files.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from galaxea import GALAXEA_ACTION_KEYS, GALAXEA_STATE_KEYS, write_synthetic_galaxea

from lerobot_policy_simvla.dataset_tools.merge_keys import merge_dataset
from lerobot_policy_simvla.envs.dataset_replay import DatasetReplayEnvConfig

PLUGINS = Path(__file__).parent / "plugins"
BIN = Path(sys.executable).parent
HELD_OUT = [1, 2]


LIBERO_CAMERAS = ("observation.images.image", "observation.images.image2")


def write_libero_like(root: Path, lengths=(6, 7, 5), camera_keys=LIBERO_CAMERAS):
    """LIBERO-shaped dataset (image dtype): random states, so every frame's state is unique."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    img = {"dtype": "image", "shape": (24, 24, 3), "names": ["height", "width", "channel"]}
    features = {key: dict(img) for key in camera_keys}
    features["observation.state"] = {"dtype": "float32", "shape": (8,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    ds = LeRobotDataset.create(
        repo_id="test/libero_like", fps=10, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(1)
    for ep, length in enumerate(lengths):
        for _ in range(length):
            frame = {key: rng.integers(0, 255, (24, 24, 3), dtype=np.uint8) for key in camera_keys}
            frame["observation.state"] = rng.normal(size=8).astype(np.float32)
            frame["action"] = rng.uniform(-1, 1, size=7).astype(np.float32)
            frame["task"] = ["pick up the black bowl", "put the bowl on the plate"][ep % 2]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("replay")
    libero = write_libero_like(base / "libero")
    write_synthetic_galaxea(base / "galaxea_raw", episode_lengths=(6, 5, 7), use_videos=True)
    merge_dataset(base / "galaxea_raw", base / "galaxea", GALAXEA_STATE_KEYS, GALAXEA_ACTION_KEYS)
    return {"libero": libero, "galaxea": base / "galaxea", "galaxea_raw": base / "galaxea_raw"}


def test_merged_videos_are_hard_links_and_metadata_is_copied(datasets):
    raw, merged = datasets["galaxea_raw"], datasets["galaxea"]
    videos = sorted(p.relative_to(raw) for p in (raw / "videos").rglob("*.mp4"))
    assert len(videos) == 4
    assert all((raw / v).stat().st_ino == (merged / v).stat().st_ino for v in videos)
    tasks = Path("meta/tasks.parquet")
    assert (raw / tasks).read_bytes() == (merged / tasks).read_bytes()
    assert (raw / tasks).stat().st_ino != (merged / tasks).stat().st_ino


def recorded_actions(root: Path, keys: list[str]) -> dict[str, dict[int, np.ndarray]]:
    """{key: {episode: (T, dim)}} read straight from the parquet files."""
    out = {key: {} for key in keys}
    for path in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(path)
        episodes = table.column("episode_index").to_numpy()
        for key in keys:
            values = np.stack(
                [np.atleast_1d(np.asarray(v, np.float64)) for v in table.column(key).to_pylist()]
            )
            for ep in np.unique(episodes):
                out[key][int(ep)] = values[episodes == ep]
    return out


def dataset_observation(root: Path, episode: int, t: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    item = LeRobotDataset("test/x", root=root, episodes=[episode])[t]
    return {k: v for k, v in item.items() if k.startswith("observation.")} | {"task": item["task"]}


@pytest.mark.parametrize("name", ["libero", "galaxea"])
def test_env_serves_the_dataset_frames_under_the_dataset_keys(datasets, name):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.utils.feature_utils import dataset_to_policy_features

    root = datasets[name]
    cfg = DatasetReplayEnvConfig(root=str(root), episodes=[1], metrics_path=None)
    meta = LeRobotDatasetMetadata("test/x", root=root)
    # make_policy(env_cfg=...) sees exactly the dataset's features.
    assert env_to_policy_features(cfg) == dataset_to_policy_features(meta.features)
    vec = cfg.create_envs(n_envs=1)["dataset_replay"][1]
    env_pre, _ = cfg.get_env_processors()
    actions = recorded_actions(root, ["action"])["action"][1]
    obs, _ = vec.reset(seed=0)
    for t in range(len(actions)):
        batch = preprocess_observation(obs)
        batch["task"] = list(vec.call("task_description"))
        batch = env_pre(batch)
        expected = dataset_observation(root, 1, t)
        assert {k for k in batch if k.startswith("observation.")} == {k for k in expected if k != "task"}
        for key, value in expected.items():
            if key == "task":
                assert batch["task"] == [value]
            else:
                assert torch.equal(batch[key][0], value.float()), (key, t)
        obs, reward, terminated, truncated, _ = vec.step(actions[t][None].astype(np.float32))
        assert reward[0] == 0.0 and not truncated[0]
        assert terminated[0] == (t == len(actions) - 1)
    vec.close()


def test_cameras_outside_observation_images_are_renamed_back(tmp_path):
    from lerobot.envs.utils import preprocess_observation

    root = write_libero_like(tmp_path / "pusht_like", lengths=(3,), camera_keys=("observation.image",))
    cfg = DatasetReplayEnvConfig(root=str(root), episodes=[0])
    vec = cfg.create_envs(n_envs=1)["dataset_replay"][0]
    obs, _ = vec.reset()
    batch = cfg.get_env_processors()[0]({**preprocess_observation(obs), "task": ["t"]})
    assert "observation.image" in batch and "observation.images.image" not in batch
    assert torch.equal(batch["observation.image"][0], dataset_observation(root, 0, 0)["observation.image"])


def test_config_errors(datasets):
    with pytest.raises(ValueError, match="Merge them first"):
        DatasetReplayEnvConfig(root=str(datasets["galaxea_raw"]), episodes=[0])
    with pytest.raises(ValueError, match="held-out episodes"):
        DatasetReplayEnvConfig(root=str(datasets["libero"]))
    with pytest.raises(ValueError, match=r"Episodes \[7\]"):
        DatasetReplayEnvConfig(root=str(datasets["libero"]), episodes=[7])


def save_echo_policy(dataset_root: Path, out: Path) -> Path:
    sys.path.insert(0, str(PLUGINS))
    from lerobot.configs import FeatureType
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot_policy_replay_echo import (
        ReplayEchoConfig,
        ReplayEchoPolicy,
        make_replay_echo_pre_post_processors,
    )

    features = dataset_to_policy_features(LeRobotDatasetMetadata("test/x", root=dataset_root).features)
    cfg = ReplayEchoConfig(
        dataset_root=str(dataset_root),
        device="cpu",
        push_to_hub=False,
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={"action": features["action"]},
    )
    ReplayEchoPolicy(cfg).save_pretrained(out)
    for pipeline in make_replay_echo_pre_post_processors(cfg):
        pipeline.save_pretrained(out)
    return out


def lerobot_eval(policy: Path, root: Path, out: Path, *extra: str) -> tuple[dict, dict]:
    # The test policy is found through its dist-info on PYTHONPATH, like an installed plugin:
    # --policy.discover_packages_path cannot be combined with --policy.path in lerobot-eval 0.6.1.
    pythonpath = os.pathsep.join([str(PLUGINS), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": pythonpath}
    args = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={policy}",
        "--policy.device=cpu",
        "--env.type=dataset_replay",
        f"--env.root={root}",
        f"--env.episodes={HELD_OUT}",
        f"--output_dir={out}",
        *extra,
    ]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, f"{proc.stdout[-2000:]}\n{proc.stderr[-5000:]}"
    return json.loads((out / "eval_info.json").read_text()), json.loads(
        (out / "replay_metrics.json").read_text()
    )


@pytest.mark.parametrize("name", ["libero", "galaxea"])
def test_lerobot_eval_scores_recorded_and_zero_actions(datasets, name, tmp_path):
    root = datasets[name]
    policy = save_echo_policy(root, tmp_path / "policy")
    keys = list(GALAXEA_ACTION_KEYS) if name == "galaxea" else ["action"]
    # Independent reference: the per-key recorded actions (for Galaxea, from the unmerged source).
    source = recorded_actions(datasets["galaxea_raw"] if name == "galaxea" else root, keys)

    info, metrics = lerobot_eval(
        policy, root, tmp_path / "recorded", "--eval.n_episodes=1", "--eval.batch_size=1"
    )
    assert [t["task_id"] for t in info["per_task"]] == HELD_OUT
    assert info["overall"]["n_episodes"] == len(HELD_OUT)
    assert info["overall"]["avg_sum_reward"] == 0.0
    assert [r["episode_index"] for r in metrics["per_rollout"]] == HELD_OUT
    assert all(v == 0.0 for r in metrics["per_rollout"] for v in r["mse"].values())
    assert set(metrics["aggregated"]["mse"]) == {"action", *keys}
    # Each episode runs to its last frame.
    assert [r["n_steps"] for r in metrics["per_rollout"]] == [len(source[keys[0]][ep]) for ep in HELD_OUT]

    # Zeros, with 2 rollouts per episode (two sub-envs) to exercise batching.
    info, metrics = lerobot_eval(
        policy, root, tmp_path / "zeros", "--policy.mode=zeros", "--eval.n_episodes=2", "--eval.batch_size=2"
    )
    assert len(metrics["per_rollout"]) == 2 * len(HELD_OUT)
    for task in info["per_task"]:
        ep = task["task_id"]
        everything = np.concatenate([source[k][ep] for k in keys], axis=1)
        np.testing.assert_allclose(task["metrics"]["sum_rewards"], [-np.mean(everything**2)] * 2, rtol=1e-5)
        for record in (r for r in metrics["per_rollout"] if r["episode_index"] == ep):
            for key in keys:
                np.testing.assert_allclose(record["mse"][key], np.mean(source[key][ep] ** 2), rtol=1e-6)
                np.testing.assert_allclose(record["l1"][key], np.mean(np.abs(source[key][ep])), rtol=1e-6)
            np.testing.assert_allclose(record["mse"]["action"], np.mean(everything**2), rtol=1e-6)
    per_episode_mse = [np.mean(np.concatenate([source[k][ep] for k in keys], axis=1) ** 2) for ep in HELD_OUT]
    np.testing.assert_allclose(info["overall"]["avg_sum_reward"], -np.mean(per_episode_mse), rtol=1e-5)
    np.testing.assert_allclose(metrics["aggregated"]["mse"]["action"], np.mean(per_episode_mse), rtol=1e-6)
