"""Every place LeRobot 0.6.1 (PyPI) and LeRobot main (the next release) differ for this plugin, and the
LeRobot names the plugin replaces.

Each difference is detected by capability (a signature, an attribute), never by the version string, and
each comment names the LeRobot (or torch) that needs the branch. tests/test_lerobot_versions.py pins what is
read here.

Importing the plugin replaces nothing of LeRobot's (nor touches its logging): the two LeRobot names the plugin
replaces are replaced by `install_lerobot_patches`, which a SimVLA policy calls when it is built. (LeRobot's
torchcodec load-error block is left as LeRobot logs it: docs/lerobot_versions.md gives the one-line fix.)
"""

import functools
import inspect

import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.policies.pretrained import PreTrainedPolicy

# 0.6.1: `_save_pretrained(save_directory, state_dict=None)` (train passes an FSDP-gathered state dict).
# main: `_save_pretrained(save_directory)`: the base gathers a sharded model itself and writes on rank 0.
SAVE_TAKES_STATE_DICT = "state_dict" in inspect.signature(PreTrainedPolicy._save_pretrained).parameters

# 0.6.1: the model card is the policy's method `generate_model_card`, which SimVLAPolicy overrides (a hook).
# main: a free function `lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)`, built
# from the config alone, with no hook for a policy's own text: `install_lerobot_patches` wraps it.
CARD_IS_A_POLICY_METHOD = hasattr(PreTrainedPolicy, "generate_model_card")

# Both: LeRobot's own query of a sample's other frames, which `install_lerobot_patches` replaces.
LEROBOTS_DELTA_QUERY = DatasetReader._query_hf_dataset


def save_base_policy(policy: PreTrainedPolicy, save_directory, state_dict) -> None:
    """LeRobot's own `_save_pretrained` (config.json + model.safetensors), whichever signature it has."""
    if SAVE_TAKES_STATE_DICT:  # 0.6.1
        PreTrainedPolicy._save_pretrained(policy, save_directory, state_dict=state_dict)
    elif state_dict is not None:  # main gathers a sharded model's weights itself
        raise ValueError(
            "this LeRobot's PreTrainedPolicy._save_pretrained takes no state_dict (it gathers the weights "
            "itself): call save_pretrained(directory) without one"
        )
    else:
        PreTrainedPolicy._save_pretrained(policy, save_directory)


def install_lerobot_patches() -> None:
    """The one place the plugin replaces LeRobot names. Called by `SimVLAPolicy.__init__` (never at import);
    idempotent, so every policy built calls it.

    Replaces, on both LeRobots, `DatasetReader._query_hf_dataset` (`read_delta_frames_by_column`).
    Replaces, on LeRobot main only (on 0.6.1 the card is the policy's method):
      `lerobot.common.train_utils.generate_model_card`: a wrapper that renders LeRobot's card, then, for a
      config of type "simvla", appends SimVLA's section and names the VLM as `base_model`
      (`checkpoint.add_simvla_card_section`); other configs get LeRobot's card unchanged. Main's callers
      look the name up when they run (`publish_trained_model`, the card lerobot-train pushes; the
      normalization-migration script imports it inside its function), after the policy was built.
      `lerobot-convert-dcp --push_to_hub` builds no policy: it imports no plugin (a simvla config.json then
      does not parse and LeRobot publishes without a card), and with the plugin loaded by
      `--<field>.discover_packages_path` its card is LeRobot's alone.
    """
    DatasetReader._query_hf_dataset = read_delta_frames_by_column
    if CARD_IS_A_POLICY_METHOD:
        return
    from lerobot.common import train_utils

    lerobot_card = train_utils.generate_model_card
    if getattr(lerobot_card, "_adds_simvla_section", False):
        return
    from .checkpoint import add_simvla_card_section  # here: compat is the layer the other modules import

    @functools.wraps(lerobot_card)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        card = lerobot_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if getattr(model_cfg, "type", None) == "simvla":
            add_simvla_card_section(card, model_cfg, cfg.dataset.repo_id if cfg is not None else None)
        return card

    generate_model_card._adds_simvla_section = True
    train_utils.generate_model_card = generate_model_card


def read_delta_frames_by_column(self: DatasetReader, query_indices: dict[str, list[int]]) -> dict:
    """LeRobot's query of a sample's other frames (the action chunk), reading each queried column alone.

    Both LeRobots index the whole rows of those frames: since `datasets` 4.4 a dataset with a custom transform
    (LeRobot always sets one) formats every column of an indexed row, so on a dataset that stores its cameras
    as images each sample decodes chunk_size × cameras frames it throws away (lerobot #4392). A one-column
    view (`select_columns`, a zero-copy projection that keeps the column-wise transform) reads the same
    values (a quick-start sample: 181 → 48 ms on a 2-core AMD EPYC, 2026-12-22, with other work beside it).
    Video keys are decoded elsewhere, as before."""
    views = self.__dict__.get("_simvla_column_views")
    if views is None or views[0] is not self.hf_dataset:  # one set of views per loaded table
        views = self._simvla_column_views = (self.hf_dataset, {})
    result = {}
    for key, indices in query_indices.items():
        if key in self._meta.video_keys:
            continue
        if self._absolute_to_relative_idx is not None:
            indices = [self._absolute_to_relative_idx[i] for i in indices]
        if key not in views[1]:
            views[1][key] = self.hf_dataset.select_columns(key)
        result[key] = torch.stack(views[1][key][indices][key])
    return result
