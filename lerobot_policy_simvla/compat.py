"""Every place LeRobot 0.6.1 (PyPI) and LeRobot main (the next release) differ for this plugin, and the
torch releases pyproject admits.

Each difference is detected by capability (a signature, an attribute), never by the version string, and
each comment names the LeRobot (or torch) that needs the branch. tests/test_lerobot_versions.py pins what is
read here.

Importing the plugin replaces nothing of LeRobot's (nor touches its logging): the one LeRobot name the plugin
replaces, and only on LeRobot main, is replaced by `install_lerobot_patches`, which a SimVLA policy calls when
it is built. (LeRobot's torchcodec load-error block is left as LeRobot logs it: docs/lerobot_versions.md
gives the one-line fix.)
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

# 0.6.1: the model card is the policy's method `generate_model_card`, which SimVLAPolicy overrides (a hook).
# main: a free function `lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)`, built
# from the config alone, with no hook for a policy's own text: `install_lerobot_patches` wraps it.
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


def install_lerobot_patches() -> None:
    """The one place the plugin replaces a LeRobot name. Called by `SimVLAPolicy.__init__` (never at import);
    idempotent, so every policy built calls it.

    Replaces, on LeRobot main only (on 0.6.1 it does nothing: the card is the policy's method there):
      `lerobot.common.train_utils.generate_model_card`: a wrapper that renders LeRobot's card, then, for a
      config of type "simvla", appends SimVLA's section and names the VLM as `base_model`
      (`checkpoint.add_simvla_card_section`); other configs get LeRobot's card unchanged. Main's callers
      look the name up when they run (`publish_trained_model`, the card lerobot-train pushes; the
      normalization-migration script imports it inside its function), after the policy was built.
      `lerobot-convert-dcp --push_to_hub` builds no policy: it imports no plugin (a simvla config.json then
      does not parse and LeRobot publishes without a card), and with the plugin loaded by
      `--<field>.discover_packages_path` its card is LeRobot's alone.
    """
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
