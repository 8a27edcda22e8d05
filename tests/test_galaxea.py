"""Galaxea R1 Lite schema end to end: merge per-key features, the real lerobot-train with the Table 8 preset
(tiny Florence-2 in place of Florence-2-large), then open-loop lerobot-eval through `dataset_replay`."""

import json

import pytest
import torch
from conftest import make_batch, make_config, run_cli, tiny_policy_flags, train_two_steps
from galaxea import GALAXEA_ACTION_KEYS, GALAXEA_STATE_KEYS, write_synthetic_galaxea

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.dataset_tools.merge_keys import merge_dataset
from lerobot_policy_simvla.tools.presets import preset_path

CAMERAS = (
    '["observation.images.head_rgb","observation.images.left_wrist_rgb","observation.images.right_wrist_rgb"]'
)


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    root = tmp_path_factory.mktemp("galaxea")
    write_synthetic_galaxea(root / "raw")
    merge_dataset(root / "raw", root / "merged", GALAXEA_STATE_KEYS, GALAXEA_ACTION_KEYS)
    return root / "merged"


def test_train_with_the_galaxea_preset_and_replay_eval(merged, tiny_florence2, tmp_path):
    """On a copy edited by LeRobot's own dataset tool: the per-key layout must survive it."""
    edited = tmp_path / "edited"
    run_cli(
        "lerobot-edit-dataset",
        "--repo_id=local/galaxea",
        f"--root={merged}",
        "--new_repo_id=local/galaxea_edited",
        f"--new_root={edited}",
        "--operation.type=delete_episodes",
        "--operation.episode_indices=[0]",
    )
    ckpt = train_two_steps(
        tmp_path / "run",
        f"--config_path={preset_path('galaxea_r1lite')}",
        "--dataset.repo_id=local/galaxea_edited",
        f"--dataset.root={edited}",
        "--dataset.video_backend=pyav",
        *tiny_policy_flags(tiny_florence2),
    )
    config = json.loads((ckpt / "config.json").read_text())
    assert (
        config["chunk_size"] == 30
        and config["task_segment"] == -1
        and config["scheduler_warmup_steps"] == 1000
    )
    assert [k for k, _ in config["action_layout"]] == list(GALAXEA_ACTION_KEYS)
    policy = SimVLAPolicy.from_pretrained(ckpt)
    parts = policy.split_action(torch.zeros(1, 26))
    assert list(parts) == list(GALAXEA_ACTION_KEYS) and parts["action.left_arm"].shape == (1, 6)

    run_cli(
        "lerobot-eval",
        f"--policy.path={ckpt}",
        "--env.type=dataset_replay",
        "--env.repo_id=local/galaxea_edited",
        f"--env.root={edited}",
        "--env.episodes=[1]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    )
    metrics = json.loads((tmp_path / "eval" / "replay_metrics.json").read_text())
    assert set(metrics["aggregated"]["mse"]) >= set(GALAXEA_ACTION_KEYS)  # per key (+ the whole action)
    assert all(v > 0 for v in metrics["aggregated"]["mse"].values())  # an untrained policy is not perfect
    assert (tmp_path / "eval" / "eval_info.json").is_file()


def test_english_part_of_chinese_at_english_tasks_is_used(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, task_segment=-1))
    batch = {k: v[:1] for k, v in make_batch().items() if k != "task"}
    ids = policy.prepare_inputs(batch | {"task": ["把玩偶放进盒子@store the dolls in the box"]}).input_ids
    plain = SimVLAPolicy(make_config(tiny_smolvlm))
    ref = plain.prepare_inputs(batch | {"task": ["store the dolls in the box"]}).input_ids
    assert torch.equal(ids, ref)


def test_missing_camera_key_is_named(tiny_smolvlm):
    with pytest.raises(ValueError, match="observation.images.head_rgb"):
        SimVLAPolicy(make_config(tiny_smolvlm, camera_keys=["observation.images.head_rgb"]))
