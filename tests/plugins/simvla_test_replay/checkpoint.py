"""Turn one episode of a local LeRobot dataset into a replay-policy checkpoint for lerobot-eval."""

from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from .configuration_replay import ReplayConfig
from .modeling_replay import ReplayPolicy


def save_replay_checkpoint(dataset_root: str | Path, repo_id: str, episode: int, out_dir: str | Path) -> int:
    """Save a checkpoint replaying `episode`'s actions to `out_dir`; returns the number of steps."""
    dataset = LeRobotDataset(repo_id, root=dataset_root, episodes=[episode])
    actions = torch.stack([torch.as_tensor(a) for a in dataset.hf_dataset["action"]])
    features = dataset.meta.features
    input_features = {  # cameras are stored (H, W, C); policies see (C, H, W)
        key: PolicyFeature(FeatureType.VISUAL, tuple(features[key]["shape"][i] for i in (2, 0, 1)))
        for key in dataset.meta.camera_keys
    }
    state_shape = tuple(features["observation.state"]["shape"])
    input_features["observation.state"] = PolicyFeature(FeatureType.STATE, state_shape)
    config = ReplayConfig(
        device="cpu",
        push_to_hub=False,
        n_steps=len(actions),
        input_features=input_features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (actions.shape[1],))},
    )
    ReplayPolicy(config, actions=actions).save_pretrained(out_dir)
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=None)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return len(actions)
