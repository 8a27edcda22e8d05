"""Every LeRobot workaround of the plugin, each with the LeRobot behaviour it meets and what retires it.

`WORKAROUNDS` lists them; tests/test_lerobot_versions.py checks that list against this file, and fails on a
command-line read, a replaced LeRobot name or an attribute guard anywhere else in the package. The
differences between LeRobot 0.6.1 and main are detected by capability (a signature, an attribute), never by
the version string. Importing the plugin replaces nothing of LeRobot's: `install_lerobot_patches` does, when
a SimVLA policy is built.
"""

import contextlib
import contextvars
import functools
import inspect
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs import parser
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import DataProcessorPipeline
from safetensors import SafetensorError

logger = logging.getLogger(__name__)
VLM_SUBDIR = "vlm"  # VLM config + tokenizer inside every checkpoint: it rebuilds without the base VLM

WORKAROUNDS = {  # name in this file: (the LeRobot behaviour it meets, the condition that retires it)
    "save_base_policy": (
        "0.6.1's PreTrainedPolicy._save_pretrained takes FSDP's gathered state_dict; main's takes none",
        "0.6.1 is no longer supported",
    ),
    "install_lerobot_patches": (
        "main's model card is the free function train_utils.generate_model_card, with no policy hook",
        "LeRobot's card takes a section from the policy or its config",
    ),
    "read_delta_frames_by_column": (
        "DatasetReader._query_hf_dataset decodes every camera of each action frame it drops (lerobot #4392)",
        "LeRobot reads a delta query's columns alone",
    ),
    "lerobot_cli_arg": (
        "make_policy passes no --resume or --rename_map, make_env no --output_dir (lerobot_train/eval.py)",
        "LeRobot passes them to the policy and the env config",
    ),
    "RolloutCompileGuard": (
        "lerobot-rollout --use_torch_compile wraps predict_action_chunk in torch.compile (tokenizer, checks)",
        "lerobot-rollout lets a policy with its own compile flag compile itself",
    ),
    "ConfigSavesVLMFolder": (
        "main's DCP-only and PEFT checkpoints save the config alone, without the policy's vlm/ folder",
        "LeRobot saves a policy's extra files with every config it writes",
    ),
    "OldFieldNames": (
        "LeRobot parses config.json with draccus, which refuses unknown fields, before plugin code runs",
        "no supported checkpoint holds an old name (a re-save writes the new one)",
    ),
    "class_with_wrap_units": (
        "main's set_fsdp_wrap_modules reads _fsdp_wrap_modules from type(policy); units depend on the VLM",
        "LeRobot reads the wrap units from the policy instance",
    ),
    "load_step_state_naming_the_file": (
        "the processor loader reads a state file unguarded: 'header too small', no file and no fix named",
        "LeRobot's processor loader names the state file and a fix when it cannot read it",
    ),
    "_action_queue": (
        "main's PreTrainedPolicy._action_queue_attrs clears SimVLAPolicy's queue by this name (rollout)",
        "never: LeRobot's contract, listed so that a rename fails a test, not a rollout",
    ),
}

# --- LeRobot 0.6.1 and main ---------------------------------------------------------------------------------
# 0.6.1: `_save_pretrained(save_directory, state_dict=None)`; main: `_save_pretrained(save_directory)`.
SAVE_TAKES_STATE_DICT = "state_dict" in inspect.signature(PreTrainedPolicy._save_pretrained).parameters
# 0.6.1: the card is the policy's method `generate_model_card`; main: a free function in train_utils.
CARD_IS_A_POLICY_METHOD = hasattr(PreTrainedPolicy, "generate_model_card")
LEROBOTS_DELTA_QUERY = DatasetReader._query_hf_dataset  # LeRobot's own, which the patch falls back to


def save_base_policy(policy: PreTrainedPolicy, save_directory, state_dict) -> None:
    """LeRobot's own `_save_pretrained` (config.json + model.safetensors), whichever signature it has."""
    if SAVE_TAKES_STATE_DICT:
        PreTrainedPolicy._save_pretrained(policy, save_directory, state_dict=state_dict)
    elif state_dict is not None:
        raise ValueError(
            "this LeRobot's PreTrainedPolicy._save_pretrained takes no state_dict (it gathers the weights "
            "itself): call save_pretrained(directory) without one"
        )
    else:
        PreTrainedPolicy._save_pretrained(policy, save_directory)


def install_lerobot_patches(dataset_meta=None, card_section=None) -> None:
    """The one place the plugin replaces LeRobot names; idempotent, called by every SimVLA policy built.

    - `DatasetReader._query_hf_dataset` becomes `read_delta_frames_by_column`, which reads by column only the
      datasets whose metadata a SimVLA policy was built with (`dataset_meta`, as lerobot-train passes it);
      every other dataset in the process keeps LeRobot's own query.
    - On main, `lerobot.common.train_utils.generate_model_card` renders LeRobot's card, then appends SimVLA's
      section (`card_section`, checkpoint.add_simvla_card_section, given by the policy) for a SimVLA config;
      other configs get LeRobot's card unchanged. Main's callers look the name up when they run.
    - `DataProcessorPipeline._load_step_state` becomes `load_step_state_naming_the_file`: a step that says
      what a bad state file means (SimVLA's checked (un)normalizer, which also installs these patches when it
      is built, before LeRobot's loader reads its file) raises that; every other step, LeRobot's own error.
    """
    if dataset_meta is not None:
        dataset_meta._simvla_reads_by_column = True  # an attribute: it survives the DataLoader's workers
    DatasetReader._query_hf_dataset = read_delta_frames_by_column
    if not getattr(DataProcessorPipeline._load_step_state, "_names_the_state_file", False):
        DataProcessorPipeline._load_step_state = load_step_state_naming_the_file(
            DataProcessorPipeline.__dict__["_load_step_state"].__func__
        )
    if CARD_IS_A_POLICY_METHOD or card_section is None:
        return
    from lerobot.common import train_utils

    lerobot_card = train_utils.generate_model_card
    if getattr(lerobot_card, "_adds_simvla_section", False):
        return

    @functools.wraps(lerobot_card)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        card = lerobot_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if isinstance(model_cfg, ConfigSavesVLMFolder):  # simvla and simvla2
            card_section(card, model_cfg, cfg.dataset.repo_id if cfg is not None else None)
        return card

    generate_model_card._adds_simvla_section = True
    train_utils.generate_model_card = generate_model_card


def load_step_state_naming_the_file(lerobot_load):
    """LeRobot's `_load_step_state(cls, step, step_entry, model_id, base_path, ...)` (a classmethod), where a
    step with `state_file_error(file, error)` raises what that returns when its state file is missing, empty
    or truncated, instead of LeRobot's FileNotFoundError or safetensors' own error."""

    @functools.wraps(lerobot_load)
    def _load_step_state(cls, step, step_entry, *args, **kwargs):
        try:
            return lerobot_load(cls, step, step_entry, *args, **kwargs)
        except (FileNotFoundError, SafetensorError) as e:
            explain = getattr(step, "state_file_error", None)
            if explain is None or "state_file" not in step_entry:
                raise
            base = kwargs.get("base_path", args[1] if len(args) > 1 else None)  # both LeRobots: 2nd after
            name = step_entry["state_file"]
            raise explain(Path(base) / name if base else name, e) from e

    _load_step_state._names_the_state_file = True
    return classmethod(_load_step_state)


def read_delta_frames_by_column(self: DatasetReader, query_indices: dict[str, list[int]]) -> dict:
    """LeRobot's query of a sample's other frames (the action chunk), reading each queried column alone.

    Since `datasets` 4.4 a dataset with a custom transform (LeRobot always sets one) formats every column of
    an indexed row, so each sample decodes chunk_size × cameras frames it throws away. A one-column view
    (`select_columns`, zero-copy, keeping the transform) reads the same values. Video keys are decoded
    elsewhere, as before. The figure: docs/benchmarks.md."""
    if not getattr(self._meta, "_simvla_reads_by_column", False):
        return LEROBOTS_DELTA_QUERY(self, query_indices)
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


# --- what LeRobot does not pass on -----------------------------------------------------------------------
def lerobot_cli_arg(name: str) -> str | None:
    """A flag of the running LeRobot command (`--resume`, `--rename_map`, `--output_dir`), read as LeRobot
    reads `--policy.path`; None when it was not given."""
    return parser.parse_arg(name)


def is_resume() -> bool:
    return str(lerobot_cli_arg("resume")).lower() in ("true", "1", "yes")


def cli_rename_map() -> dict[str, str]:
    return json.loads(lerobot_cli_arg("rename_map") or "{}")


class RolloutCompileGuard:
    """With compile_model on, lerobot-rollout's second torch.compile wrapper of predict_action_chunk is
    declined (the compiled tensors-to-actions function is already in place)."""

    def __setattr__(self, name, value):
        if (
            name == "predict_action_chunk"
            and self.config.compile_model
            and getattr(value, "_torchdynamo_orig_callable", None) == self.predict_action_chunk
        ):
            logger.info("predict_action_chunk stays eager: compile_model already compiles views → actions")
            return
        super().__setattr__(name, value)


_WRAP_CLASSES: dict = {}


def class_with_wrap_units(policy, units: list[str]) -> None:
    """Give `policy` a class of its own whose `_fsdp_wrap_modules` are `units` (one subclass per list of
    units, with the base's name), so two policies with different backbones in one process keep theirs."""
    base = getattr(type(policy), "_simvla_base", type(policy))
    key = (base, tuple(units))
    if key not in _WRAP_CLASSES:
        attrs = {"_fsdp_wrap_modules": list(units), "_simvla_base": base, "__module__": base.__module__}
        _WRAP_CLASSES[key] = type(base.__name__, (base,), {**attrs, "__qualname__": base.__qualname__})
    policy.__class__ = _WRAP_CLASSES[key]


# --- the config ----------------------------------------------------------------------------------------
class ConfigSavesVLMFolder:
    """Every save of the config writes vlm/ (VLM config + tokenizer) beside config.json. The policy sets
    `vlm_config_and_tokenizer` (not a field) when it is built."""

    vlm_config_and_tokenizer = None

    def _save_pretrained(self, save_directory) -> None:
        super()._save_pretrained(save_directory)
        if self.vlm_config_and_tokenizer is not None:
            vlm_config, tokenizer = self.vlm_config_and_tokenizer
            vlm_config.save_pretrained(Path(save_directory) / VLM_SUBDIR)
            tokenizer.save_pretrained(Path(save_directory) / VLM_SUBDIR, legacy_format=False)


@dataclass
class OldFieldNames:
    """Renamed fields, kept for the config.json files that hold them; `move_renamed_fields` moves each value
    to its new field when the config is built."""

    context_attends_actions: bool | None = None  # now prefix_cache (= not context_attends_actions)


_WARN_RENAMES = contextvars.ContextVar("simvla_warn_renames", default=True)


@contextlib.contextmanager
def renamed_fields_warn(warn: bool):
    """Whether configs built inside warn of their renamed fields (off for a file read a second time)."""
    token = _WARN_RENAMES.set(warn)
    try:
        yield
    finally:
        _WARN_RENAMES.reset(token)


def move_renamed_fields(config) -> None:
    if config.context_attends_actions is None:
        return
    prefix_cache = not config.context_attends_actions
    if config.prefix_cache and not prefix_cache:
        raise ValueError(
            "context_attends_actions=True (its old name: a config saved before the rename) and "
            "prefix_cache=True disagree: keep only prefix_cache"
        )
    if _WARN_RENAMES.get():
        logger.warning(
            "context_attends_actions is now prefix_cache: read context_attends_actions=%s as prefix_cache=%s "
            "(saving the checkpoint again writes the new name)",
            config.context_attends_actions,
            prefix_cache,
        )
    config.prefix_cache, config.context_attends_actions = prefix_cache, None
