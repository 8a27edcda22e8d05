"""merge_dataset / split / merge on a synthetic dataset with the exact Galaxea schema."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from galaxea import (
    GALAXEA_ACTION_KEYS,
    GALAXEA_ACTION_SHAPES,
    GALAXEA_STATE_KEYS,
    GALAXEA_STATE_SHAPES,
    write_synthetic_galaxea,
)

from lerobot_policy_simvla.action_layout import entry_names, layout_from_names, read_layouts, split
from lerobot_policy_simvla.dataset_tools.merge_keys import merge, merge_dataset

LENGTHS = (7, 5, 6)


@pytest.fixture(scope="module")
def galaxea(tmp_path_factory):
    """Image-dtype Galaxea dataset (the replay tests cover the video path) and its merge."""
    root = tmp_path_factory.mktemp("keys") / "galaxea"
    write_synthetic_galaxea(root, episode_lengths=LENGTHS, use_videos=False)
    merged = root.parent / "merged"
    merge_dataset(root, merged, GALAXEA_STATE_KEYS, GALAXEA_ACTION_KEYS, repo_id="test/merged")
    return root, merged


def _columns(root, keys) -> dict[str, np.ndarray]:
    """Whole columns straight from the parquet files, as (N, dim) arrays."""
    tables = [pq.read_table(p, columns=list(keys)) for p in sorted((root / "data").rglob("*.parquet"))]
    out = {}
    for key in keys:
        rows = [
            np.atleast_1d(np.asarray(v, dtype=np.float64)) for t in tables for v in t.column(key).to_pylist()
        ]
        out[key] = np.stack(rows)
    return out


def _episode_index(root) -> np.ndarray:
    return np.concatenate(
        [
            pq.read_table(p, columns=["episode_index"]).column(0).to_numpy()
            for p in sorted((root / "data").rglob("*.parquet"))
        ]
    )


STATE_ENTRY = [(k, GALAXEA_STATE_SHAPES[k]) for k in GALAXEA_STATE_KEYS]
ACTION_ENTRY = [(k, GALAXEA_ACTION_SHAPES[k]) for k in GALAXEA_ACTION_KEYS]


def layouts_of(root):
    return read_layouts(json.loads((root / "meta/info.json").read_text())["features"])


def test_layout_names_round_trip_and_reject_other_names():
    assert layout_from_names(entry_names(ACTION_ENTRY)) == ACTION_ENTRY
    for names in (None, [], ["x", "y"], ["shoulder_pan.pos"], ["action.a.1"], ["action.a.0", "action.a.2"]):
        assert layout_from_names(names) is None, names


def test_split_and_merge_are_exact_inverses():
    x = torch.randn(2, 5, 26, dtype=torch.float64)
    parts = split(x, ACTION_ENTRY)
    assert [p.shape[-1] for p in parts.values()] == [d for _, d in ACTION_ENTRY]
    assert torch.equal(merge(parts, ACTION_ENTRY), x)
    assert all(
        torch.equal(a, b)
        for a, b in zip(split(merge(parts, ACTION_ENTRY), ACTION_ENTRY).values(), parts.values(), strict=True)
    )
    arr = np.random.default_rng(0).normal(size=(3, 26))
    assert np.array_equal(merge(split(arr, ACTION_ENTRY), ACTION_ENTRY), arr)
    with pytest.raises(ValueError, match="needs 26"):
        split(torch.zeros(4, 25), ACTION_ENTRY)
    with pytest.raises(ValueError, match="action.left_arm"):
        merge({k: v for k, v in parts.items() if k != "action.left_arm"}, ACTION_ENTRY)


def test_layout_features_and_data(galaxea):
    src, dst = galaxea
    layout = layouts_of(dst)
    assert layout == {"observation.state": STATE_ENTRY, "action": ACTION_ENTRY}
    assert layouts_of(src) is None

    info = json.loads((dst / "meta/info.json").read_text())
    features = info["features"]
    assert not any(k in features for k in GALAXEA_STATE_KEYS + GALAXEA_ACTION_KEYS)
    assert features["observation.state"]["shape"] == [18]
    assert features["action"]["shape"] == [26]
    names = features["action"]["names"]
    assert names[:7] == [f"action.left_arm.{i}" for i in range(6)] + ["action.right_arm.0"]
    assert features["action"]["names"][12:14] == ["action.left_gripper.0", "action.right_gripper.0"]
    assert features["action"]["names"][-1] == "action.chassis.velocities.5"
    assert "observation.state.chassis.imu" in features  # unmerged keys are kept

    # The merged columns are exactly the per-key columns concatenated; everything else is untouched.
    src_cols = _columns(src, GALAXEA_STATE_KEYS + GALAXEA_ACTION_KEYS + ("observation.state.chassis.imu",))
    dst_cols = _columns(dst, ("observation.state", "action", "observation.state.chassis.imu"))
    for target, entry in layout.items():
        for key, part in split(dst_cols[target], entry).items():
            assert np.array_equal(part, src_cols[key]), key
    assert np.array_equal(
        dst_cols["observation.state.chassis.imu"], src_cols["observation.state.chassis.imu"]
    )
    src_img = pq.read_table(
        sorted((src / "data").rglob("*.parquet"))[0], columns=["observation.images.head_rgb"]
    )
    dst_img = pq.read_table(
        sorted((dst / "data").rglob("*.parquet"))[0], columns=["observation.images.head_rgb"]
    )
    assert src_img.equals(dst_img)
    assert pq.ParquetFile(sorted((dst / "data").rglob("*.parquet"))[0]).num_row_groups == len(LENGTHS)


def test_merged_stats_equal_stats_recomputed_from_data(galaxea):
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.io_utils import load_stats

    src, dst = galaxea
    stats = load_stats(dst)
    features = json.loads((dst / "meta/info.json").read_text())["features"]
    cols = _columns(dst, ("observation.state", "action"))
    episodes = _episode_index(dst)
    per_episode = [
        compute_episode_stats({k: v[episodes == ep].astype(np.float32) for k, v in cols.items()}, features)
        for ep in range(len(LENGTHS))
    ]
    recomputed = aggregate_stats(per_episode)
    for target in ("observation.state", "action"):
        assert set(stats[target]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
        for name, value in recomputed[target].items():
            np.testing.assert_allclose(
                stats[target][name], value, rtol=1e-6, atol=1e-9, err_msg=f"{target}/{name}"
            )

    # Per-episode stats in meta/episodes are merged the same way.
    ep_table = pq.read_table(sorted((dst / "meta/episodes").rglob("*.parquet"))[0])
    assert not any(n.startswith("stats/action.left_arm/") for n in ep_table.column_names)
    for ep, ep_stats in enumerate(per_episode):
        for name in ("mean", "std", "q50", "count"):
            got = np.asarray(ep_table.column(f"stats/action/{name}")[ep].as_py())
            np.testing.assert_allclose(got, ep_stats["action"][name], rtol=1e-6, atol=1e-9)

    # Untouched features keep their stats.
    assert np.array_equal(
        stats["observation.state.chassis.imu"]["mean"],
        load_stats(src)["observation.state.chassis.imu"]["mean"],
    )


def test_merged_dataset_loads_with_action_chunks(galaxea):
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.utils.feature_utils import dataset_to_policy_features

    src, dst = galaxea
    meta = LeRobotDatasetMetadata("test/merged", root=dst)
    # What lerobot-train does for a chunking policy: only `action` gets a time window.
    delta = resolve_delta_timestamps(ACTConfig(chunk_size=4, n_action_steps=4), meta)
    assert list(delta) == ["action"]
    ds = LeRobotDataset("test/merged", root=dst, delta_timestamps=delta)
    assert ds.features["observation.images.head_rgb"]["dtype"] == "image"
    src_actions = _columns(src, GALAXEA_ACTION_KEYS)
    last = LENGTHS[0] - 2  # second-to-last frame of episode 0: 2 real steps, 2 padded
    item = ds[last]
    assert item["action"].shape == (4, 26)
    assert item["action_is_pad"].tolist() == [False, False, True, True]
    for key, part in split(item["action"][:2].double().numpy(), ACTION_ENTRY).items():
        assert np.array_equal(part, src_actions[key][last : last + 2]), key
    assert item["observation.state"].shape == (18,)
    assert item["task"] == "把玩偶放进盒子@store the dolls in the box"
    policy_features = dataset_to_policy_features(meta.features)
    assert policy_features["action"].type is FeatureType.ACTION and policy_features["action"].shape == (26,)


def test_clear_errors(galaxea, tmp_path):
    src, dst = galaxea
    available = r"'observation.state.nope'.*Available 1-D float keys: \[.*observation.state.left_arm"
    with pytest.raises(ValueError, match=available):
        merge_dataset(src, tmp_path / "a", ["observation.state.nope"], GALAXEA_ACTION_KEYS)
    with pytest.raises(ValueError, match="only 1-D float features"):
        merge_dataset(src, tmp_path / "b", GALAXEA_STATE_KEYS, ["observation.images.head_rgb"])
    with pytest.raises(ValueError, match="more than once"):
        merge_dataset(src, tmp_path / "c", GALAXEA_STATE_KEYS, ["action.left_arm", "action.left_arm"])
    with pytest.raises(ValueError, match="already has 'action'"):
        merge_dataset(dst, tmp_path / "d", ["observation.state"], ["observation.state.chassis.imu"])
    with pytest.raises(FileExistsError):
        merge_dataset(src, dst, GALAXEA_STATE_KEYS, GALAXEA_ACTION_KEYS)
    assert not (tmp_path / "a").exists()


def test_sources_are_never_modified(galaxea, tmp_path):
    """dst shares files with src through hard links; merging an already merged dataset must not write
    into src."""
    import hashlib

    _, merged = galaxea

    def digest(root):
        return {
            p.relative_to(root): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in root.rglob("*")
            if p.is_file()
        }

    before = digest(merged)
    merge_dataset(
        merged, tmp_path / "again", ["observation.state"], ["action", "observation.state.chassis.imu"]
    )
    assert digest(merged) == before
    assert layouts_of(tmp_path / "again")["action"] == [
        ("action", 26),
        ("observation.state.chassis.imu", 10),
    ]


def test_cli(galaxea, tmp_path):
    src, _ = galaxea
    proc = subprocess.run(
        [
            str(Path(sys.executable).parent / "simvla-merge-keys"),
            "--src",
            str(src),
            "--dst",
            str(tmp_path / "m"),
            "--state-keys",
            "observation.state.left_arm,observation.state.left_gripper",
            "--action-keys",
            "action.left_arm,action.left_gripper",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "action (7 dims)" in proc.stdout
    assert layouts_of(tmp_path / "m")["action"] == [("action.left_arm", 6), ("action.left_gripper", 1)]
