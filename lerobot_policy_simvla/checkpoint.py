"""Checkpoint I/O: finding, reading and checking a saved SimVLA, the vlm/ folder and the model card.

LeRobot's default loading is lenient (strict=False, missing weights only warned about); the authors'
checkpoints are reported to load half-initialised. Here every way a checkpoint can be wrong is an error
that names the file and the fix.
"""

import json
import logging
from pathlib import Path

import lerobot
import torch
from draccus.utils import DecodingError, ParsingError
from huggingface_hub import snapshot_download
from huggingface_hub.errors import HFValidationError
from safetensors import SafetensorError
from safetensors.torch import load_file

from .checks import check_weight_names
from .compat import renamed_fields_warn
from .configuration_simvla import VLM_SUBDIR, SimVLAConfig
from .configuration_simvla2 import SimVLA2Config

logger = logging.getLogger(__name__)
CONFIG_CLASSES = {"simvla": SimVLAConfig, "simvla2": SimVLA2Config}  # the policy types of this plugin
HUB_FILES = ["*.json", "*.safetensors", "*.md", "onnx/*"]  # what a hub checkpoint downloads (simvla-export)


def resolve_checkpoint_dir(name_or_path, **hub_kwargs) -> Path:
    """A local directory as is; a hub id through huggingface_hub's cache (honours HF_HUB_OFFLINE)."""
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.is_dir():
        return path
    if text.startswith((".", "/", "~")) or text.count("/") > 1 or path.exists():  # meant as a local path
        raise FileNotFoundError(f"checkpoint directory {text!r} does not exist: check the path")
    try:
        return Path(snapshot_download(text, allow_patterns=HUB_FILES, **hub_kwargs))
    except HFValidationError as e:
        raise FileNotFoundError(
            f"{text!r} is neither a local checkpoint directory nor a hub repo id of the form 'user/name'"
        ) from e


def load_config(path: Path, warn_renames: bool = True, expected: str | None = None) -> SimVLAConfig:
    """Read config.json, refusing other policy types with a clear message before draccus sees it.
    `warn_renames=False` for a file already parsed once (by LeRobot), so a renamed field warns once.
    `expected`: the one type accepted (a policy class's `name`); None takes either of CONFIG_CLASSES."""
    config_file = path / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"{config_file} not found: not a LeRobot policy checkpoint")
    try:
        kind = json.loads(config_file.read_text()).get("type")
    except json.JSONDecodeError as e:
        raise ValueError(f"{config_file} is not valid JSON ({e}): truncated or edited; re-download it") from e
    if kind not in CONFIG_CLASSES or kind != (expected or kind):
        wanted = repr(expected) if expected else " or ".join(map(repr, CONFIG_CLASSES))
        raise ValueError(
            f"{path} holds a policy of type {kind!r}, not {wanted}; load it with that policy's class"
        )
    try:
        with renamed_fields_warn(warn_renames):
            return CONFIG_CLASSES[kind].from_pretrained(path)
    except DecodingError as e:
        raise ValueError(
            f"{config_file} does not parse under this LeRobot ({lerobot.__version__}): "
            f"{' '.join(str(e).split())}. A config saved "
            "under a newer LeRobot can carry fields an older one lacks (LeRobot main's `rtc_config.mode`): "
            "load it with that LeRobot, or delete the field named above from the file"
        ) from e
    except ParsingError as e:  # a value the config refuses: draccus keeps the reason in the cause alone
        reason = e.__cause__ or e
        raise ValueError(f"{config_file}: {reason} (the value is that file's: edit it there)") from e


def load_weights(policy: torch.nn.Module, file: Path, strict: bool = True, adapt=None) -> None:
    """Load model.safetensors, turning every way it can fail into an error that names the problem.
    `adapt(weights, the model's own state dict) -> weights` runs in between (a fine-tune onto another
    embodiment: embodiment.FineTune)."""
    if not file.is_file():
        raise FileNotFoundError(f"weights file {file} not found")
    try:
        weights = load_file(file, device="cpu")
    except SafetensorError as e:
        raise ValueError(
            f"{file} is truncated or corrupt ({e}); re-download or re-save the checkpoint"
        ) from e
    if adapt is not None:
        weights = adapt(weights, policy.state_dict())
    try:
        missing, unexpected = policy.load_state_dict(weights, strict=False)
    except RuntimeError as e:  # size mismatches
        raise ValueError(f"weights in {file} do not fit this model's shapes: {e}") from e
    check_weight_names(missing, unexpected, str(file), strict)


def vlm_dir_of(path: Path) -> Path:
    vlm_dir = path / VLM_SUBDIR
    if not vlm_dir.is_dir():
        raise FileNotFoundError(
            f"{path} has no {VLM_SUBDIR}/ folder (VLM config + tokenizer): not a "
            "lerobot_policy_simvla checkpoint, or an incomplete download"
        )
    for name, what in (("config.json", "the VLM config"), ("tokenizer_config.json", "the tokenizer")):
        if not (vlm_dir / name).is_file():
            raise FileNotFoundError(
                f"{vlm_dir} has no {name} ({what}): an incomplete download or copy; re-download it"
            )
    return vlm_dir


def checkpoint_vlm_dir(config: SimVLAConfig) -> Path | None:
    """The vlm/ folder of the checkpoint a config was read from, for a policy built without from_pretrained
    (LeRobot main's DCP resume, `make_policy(defer_weight_load=True)`): the architecture then comes from
    the checkpoint, and its weights from the DCP shards, not from `vlm_model_name`."""
    if config.pretrained_path is None or not (Path(config.pretrained_path) / VLM_SUBDIR).is_dir():
        return None
    return vlm_dir_of(Path(config.pretrained_path))


def add_simvla_card_section(card, config: SimVLAConfig, dataset_repo_id):
    """LeRobot's card plus what a SimVLA user needs: the VLM as `base_model` (a hub id; a local folder is no
    base model) and a section on backbone, head, chunking and how to evaluate. From the config alone, as
    LeRobot main renders its cards (so the same text on both LeRobots)."""
    if not Path(config.vlm_model_name).exists():
        card.data.base_model = config.vlm_model_name
    c, repo = config, config.repo_id or "<this repo>"
    head = "{}, hidden {}, depth {}, heads {}".format(c.conditioning, *c.head_dims)
    steps = f"{c.n_action_steps} actions executed per plan, {c.num_inference_steps} Euler steps"
    norm = {k: v.value for k, v in c.normalization_mapping.items()}
    card.text += f"""
## SimVLA

[SimVLA](https://arxiv.org/abs/2602.18224) via [lerobot_policy_simvla](https://pypi.org/project/lerobot_policy_simvla/)
(`pip install lerobot_policy_simvla`).

| | |
|---|---|
| VLM backbone | `{c.vlm_model_name}`, images {c.image_size} px, cameras {c.cameras} |
| action head | {head} |
| chunking | H = {c.chunk_size}, {steps} |
| normalization | {norm} (stats inside the processors) |
| training data | `{dataset_repo_id}` |

Evaluate: `lerobot-eval --policy.path={repo} --env.type=libero --env.task=libero_spatial --eval.n_episodes=50`
(LIBERO example; use the env this policy was trained for).
Fine-tune: `lerobot-train --policy.path={repo} --dataset.repo_id=<dataset> --policy.push_to_hub=false`.
"""
    return card
