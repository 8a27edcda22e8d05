"""Fine-tuning a checkpoint on another robot: the layout follows the new dataset, and the few weights that
depend on the embodiment are adapted by one rule (docs/fine_tuning.md argues it).

`lerobot-train --policy.path=<checkpoint>` loads the checkpoint's config with the new dataset's action
feature but its old input features, and hands the policy the dataset's metadata. From that metadata the
policy takes the new robot's state, cameras and action layout. The rule for the weights:
  * the VLM, the head's blocks, the context projection and the norms are the checkpoint's;
  * the action encoder's columns that read the action (d_a) or the state (d_s) are re-initialised when that
    size changed; its time-embedding columns and its bias are kept (they do not depend on the robot);
  * the action decoder (weight and bias) is re-initialised when d_a changed; so is AdaLN's state
    projection weight when d_s changed (its bias is kept);
  * the position embeddings keep each context token's row when chunk_size changes (the context takes the
    positions after the H action positions), so the VLM tokens see the embeddings they were trained with;
  * the training-pass count restarts at 0, so `vlm_freeze_steps` warms up the new encoder and decoder.
"Re-initialised" means the values the new model was built with (xavier, zero bias), seeded by --seed.
A resumed run (`--resume=true`) never adapts: a checkpoint must then fit its dataset exactly.
"""

import logging

import torch
from lerobot.configs import FeatureType
from lerobot.utils.feature_utils import dataset_to_policy_features
from torch import Tensor

from .action_head import token_columns
from .compat import cli_rename_map, is_resume
from .configuration_simvla import SimVLAConfig

logger = logging.getLogger(__name__)
HEAD = "model.head."


def is_fine_tune(dataset_meta) -> bool:
    """A training dataset is given and the run is not a resume (compat.is_resume)."""
    return dataset_meta is not None and not is_resume()


def follow_the_dataset(config: SimVLAConfig, saved: SimVLAConfig, dataset_meta) -> str | None:
    """Give `config` the dataset's input features (after --rename_map), as a new policy would get them.
    Returns a description of what changed against the checkpoint `saved`, or None for the same layout."""
    rename = cli_rename_map()
    features = dataset_to_policy_features(dataset_meta.features)
    config.input_features = {
        rename.get(k, k): ft for k, ft in features.items() if ft.type is not FeatureType.ACTION
    }
    config.action_layout = None  # read from the new dataset (a simvla-merge-keys layout, or none)
    if config.camera_keys is not None and not set(config.camera_keys) <= set(config.image_features):
        config.camera_keys = None  # the checkpoint's camera names: the new robot's cameras in dataset order
    config.validate_features()  # a dataset without the state key or a camera fails here, with its fix
    changes = [
        f"{what} {old} → {new}"
        for what, old, new in (
            ("state", saved.state_dim, config.state_dim),
            ("action", saved.action_dim, config.action_dim),
            ("chunk_size", saved.chunk_size, config.chunk_size),
            ("cameras", len(saved.cameras), len(config.cameras)),  # names alone change no weight
        )
        if old != new
    ]
    if not changes:
        return None
    if config.authors_resize_via is not None:
        # the authors' eval-client pixel chain belongs to their LIBERO data, not to a new robot's frames
        changes.append(f"authors_resize_via {config.authors_resize_via} → None (one resize)")
        config.authors_resize_via = None
    return ", ".join(changes)


class FineTune:
    """One fine-tune (lerobot-train --policy.path onto a dataset): `config` follows the dataset when this is
    built, and `adapt` moves the checkpoint's weights onto the new layout when it changed."""

    def __init__(self, config: SimVLAConfig, saved: SimVLAConfig, dataset_meta):
        self.config, self.saved = config, saved
        self.new_layout = follow_the_dataset(config, saved, dataset_meta)

    def adapt(self, weights: dict[str, Tensor], fresh: dict[str, Tensor]) -> dict[str, Tensor]:
        if self.new_layout is None:
            return weights
        weights, notes = adapt_weights(weights, fresh, self.saved, self.config)
        logger.warning(
            "fine-tuning onto a new embodiment (%s): %s; every other tensor is the checkpoint's",
            self.new_layout,
            "; ".join(notes),
        )
        return weights


def plan_fine_tune(config: SimVLAConfig, saved: SimVLAConfig, dataset_meta) -> FineTune | None:
    """The fine-tune this load is, or None: a plain load or a resume, where the checkpoint must fit."""
    return FineTune(config, saved, dataset_meta) if is_fine_tune(dataset_meta) else None


def adapt_weights(
    weights: dict[str, Tensor], fresh: dict[str, Tensor], saved: SimVLAConfig, config: SimVLAConfig
) -> tuple[dict[str, Tensor], list[str]]:
    """The checkpoint's `weights` for the new layout of `config`, by the rule above; `fresh` is the new
    model's own state dict. Returns the weights and one 'name: how' entry per adapted tensor. A tensor whose
    other dimensions differ too is left as it is, for the strict load to report."""
    a, s = (saved.action_dim, config.action_dim), (saved.state_dim, config.state_dim)
    t, c = saved.head_time_dim, config.conditioning  # another head_time_dim fails the strict load
    old = token_columns(saved.action_dim, saved.state_dim, t, c)
    new = token_columns(config.action_dim, config.state_dim, t, c)
    encoder = [(f"{name} columns", (n, m)) for (name, n), (_, m) in zip(old, new, strict=True)]
    groups = {  # name → (axis, [(what, (old size, new size)), ...]) along that axis, in order
        "action_encoder.weight": (1, encoder),
        "action_decoder.weight": (0, [("rows", a)]),
        "action_decoder.bias": (0, [("entries", a)]),
        "state_proj.weight": (1, [("state columns", s)]),
    }
    out, notes = dict(weights), []
    for short, (axis, parts) in groups.items():
        name = HEAD + short
        if name not in weights or name not in fresh or weights[name].shape == fresh[name].shape:
            continue
        old, new = weights[name], fresh[name]
        if old.dim() == 2 and old.shape[1 - axis] != new.shape[1 - axis]:
            continue
        out[name], how = _merge(old, new, axis, parts)
        notes.append(f"{name}: {how}")
    if saved.chunk_size != config.chunk_size and (HEAD + "pos_emb") in weights:
        name = HEAD + "pos_emb"
        out[name] = _shift_positions(weights[name], fresh[name], saved.chunk_size, config.chunk_size)
        notes.append(f"{name}: context rows follow chunk_size {saved.chunk_size} → {config.chunk_size}")
    out["training_forward_passes"] = torch.zeros_like(weights["training_forward_passes"])
    notes.append("training_forward_passes: restarted at 0")
    return out, notes


def _merge(old: Tensor, new: Tensor, axis: int, parts) -> tuple[Tensor, str]:
    """Along `axis`, part by part: the checkpoint's slice where the part kept its size, else the new one."""
    pieces, how, i, j = [], [], 0, 0
    for what, (n_old, n_new) in parts:
        kept = n_old == n_new
        pieces.append(old.narrow(axis, i, n_old) if kept else new.narrow(axis, j, n_new))
        how.append(f"{what} kept" if kept else f"{what} re-initialised ({n_old} → {n_new})")
        i, j = i + n_old, j + n_new
    return torch.cat(pieces, axis), ", ".join(how)


def _shift_positions(old: Tensor, new: Tensor, old_h: int, new_h: int) -> Tensor:
    """pos_emb (1, max_len, hidden): rows [0, H) are the action positions, rows from H on the context's.
    Each kept row moves with its token; rows the checkpoint lacks (more actions, the tail) stay new."""
    out = new.clone()
    n = min(old_h, new_h)
    out[:, :n] = old[:, :n]
    k = old.shape[1] - max(old_h, new_h)
    out[:, new_h : new_h + k] = old[:, old_h : old_h + k]
    return out
