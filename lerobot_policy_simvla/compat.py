"""Every place LeRobot 0.6.1 (PyPI) and LeRobot main (the next release) differ for this plugin, and the
torch releases pyproject admits.

Each difference is detected by capability (a signature, an attribute), never by the version string, and
each comment names the LeRobot (or torch) that needs the branch. tests/test_lerobot_versions.py pins what is
read here.
"""

import functools
import inspect

import torch
from lerobot.policies.pretrained import PreTrainedPolicy

# torch >= 2.8: `torch.compiler.nested_compile_region` (the compiled sample_actions compiles the velocity once
# and reuses it for every Euler step). torch 2.7 lacks it: the velocity stays a plain method there, and
# torch.compile unrolls the Euler steps (the same actions, a longer compile).
nested_compile_region = getattr(torch.compiler, "nested_compile_region", lambda fn: fn)

# 0.6.1: `_save_pretrained(save_directory, state_dict=None)` (train passes an FSDP-gathered state dict).
# main: `_save_pretrained(save_directory)`: the base gathers a sharded model itself and writes on rank 0.
SAVE_TAKES_STATE_DICT = "state_dict" in inspect.signature(PreTrainedPolicy._save_pretrained).parameters

# 0.6.1: the model card is the policy's method `generate_model_card`, which SimVLAPolicy overrides.
# main: a free function `lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)`,
# built from the config alone; `add_to_model_card` wraps it so SimVLA checkpoints keep their section.
CARD_IS_A_POLICY_METHOD = hasattr(PreTrainedPolicy, "generate_model_card")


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


def add_to_model_card(decorate) -> None:
    """main only: have LeRobot's free card function call `decorate(card, model_cfg, dataset_repo_id)` on
    SimVLA configs (it renders the card of publish_trained_model and lerobot-convert-dcp). On 0.6.1 the
    policy's own `generate_model_card` does it, and this is a no-op."""
    if CARD_IS_A_POLICY_METHOD:
        return
    from lerobot.common import train_utils

    lerobot_card = train_utils.generate_model_card

    @functools.wraps(lerobot_card)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        card = lerobot_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if getattr(model_cfg, "type", None) == "simvla":
            decorate(card, model_cfg, cfg.dataset.repo_id if cfg is not None else None)
        return card

    train_utils.generate_model_card = generate_model_card
