"""Model inputs from a LeRobot batch: every check a batch must pass, then image and text preparation.

The processors hand the policy normalised state/action and float images in [0, 1] at any size. Resizing,
image normalisation and tokenisation happen here, inside the policy, so train and eval share one code
path, and the tokenizer travels in the checkpoint (vlm/) instead of being fetched from the base VLM.
A bad batch fails here with a message that names the key and the fix, before any compute.
"""

import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.configs import FeatureType
from torch import Tensor

from .configuration_simvla import SimVLAConfig

logger = logging.getLogger(__name__)


@dataclass
class ModelInputs:
    images: Tensor  # (B, V, 3, S, S): resized to image_size, normalised with image_mean / image_std
    image_mask: Tensor  # (B, V) True = a real view
    input_ids: Tensor  # (B, L) instruction tokens, padded to L = tokenizer_max_length
    text_mask: Tensor | None  # (B, L) True = a real token; None = pads attended too (mask_padding=False)
    state: Tensor  # (B, d_s) normalised proprio


class InputPreparer:
    def __init__(self, config: SimVLAConfig, tokenizer):
        self.config, self.tokenizer = config, tokenizer
        self._token_cache: dict[str, tuple[list[int], list[int]]] = {}

    def __call__(self, batch: dict) -> ModelInputs:
        state = self._state(batch)
        images = self._images(batch, state.shape[0])
        input_ids, text_mask = self._tokenize(batch.get("task"), state.shape[0], state.device)
        image_mask = torch.ones(images.shape[:2], dtype=torch.bool, device=images.device)
        return ModelInputs(
            images, image_mask, input_ids, text_mask if self.config.mask_padding else None, state
        )

    def actions(self, batch: dict) -> tuple[Tensor, Tensor | None]:
        """The training target: normalised action chunk (B, H, d_a) and its padding mask (B, H) or None."""
        actions = batch["action"]
        expected = (self.config.chunk_size, self.config.action_dim)
        if actions.dim() != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(
                f"batch['action'] has shape {tuple(actions.shape)}, expected (B, {expected[0]}, "
                f"{expected[1]}) = (batch, chunk_size, action dim of the checkpoint's features)"
            )
        check_finite("action", actions)
        return actions, batch.get("action_is_pad")

    def _state(self, batch: dict) -> Tensor:
        key = self.config.state_key
        if key not in batch:
            raise KeyError(f"batch has no {key!r}; keys: {sorted(batch)}")
        state = batch[key]
        if state.dim() != 2 or state.shape[1] != self.config.state_dim:
            raise ValueError(
                f"{key} has shape {tuple(state.shape)}, expected (B, {self.config.state_dim}) as in "
                "the checkpoint's input features"
            )
        check_finite(key, state)
        return state

    def _images(self, batch: dict, batch_size: int) -> Tensor:
        known = {k for k, ft in self.config.input_features.items() if ft.type is FeatureType.VISUAL}
        unknown = sorted(
            k
            for k in batch
            if k.startswith("observation.image") and not k.endswith("_is_pad") and k not in known
        )
        if unknown:
            raise KeyError(
                f"unknown camera(s) {unknown}: this policy was trained with {sorted(known)}. Map names "
                'with --rename_map=\'{"<env key>": "<policy key>"}\' or drop the extra camera'
            )
        size, views = self.config.image_size, []
        for cam in self.config.cameras:
            if cam not in batch:
                present = sorted(k for k in batch if k.startswith("observation.image"))
                raise KeyError(
                    f"camera {cam!r} expected by the policy is missing from the observation (cameras "
                    f'present: {present}). Map names with --rename_map=\'{{"<env key>": "{cam}"}}\''
                )
            img = batch[cam]
            if img.dim() != 4 or img.shape[1] != 3 or not img.is_floating_point():
                raise ValueError(
                    f"{cam} must be a float (B, 3, H, W) image in [0, 1], got {tuple(img.shape)} {img.dtype}"
                )
            if img.shape[0] != batch_size:
                raise ValueError(f"{cam} has batch size {img.shape[0]}, state has {batch_size}")
            check_finite(cam, img)
            if img.shape[-2:] != (size, size):
                img = F.interpolate(
                    img.float(),
                    size=(size, size),
                    mode=self.config.resize_interpolation,
                    antialias=True,
                    align_corners=False,
                )
            views.append(img)
        images = torch.stack(views, dim=1)  # (B, V, 3, S, S)
        mean = torch.tensor(self.config.image_mean, device=images.device).view(1, 1, 3, 1, 1)
        std = torch.tensor(self.config.image_std, device=images.device).view(1, 1, 3, 1, 1)
        return (images - mean) / std

    def _tokenize(self, tasks, batch_size: int, device) -> tuple[Tensor, Tensor]:
        if tasks is None:
            raise KeyError("batch has no 'task' (the instruction); LeRobot datasets and envs provide it")
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if len(tasks) != batch_size:
            raise ValueError(f"got {len(tasks)} task strings for a batch of {batch_size}")
        ids, masks = zip(*(self._tokenize_one(t) for t in tasks), strict=True)
        return torch.tensor(ids, device=device), torch.tensor(masks, device=device, dtype=torch.bool)

    def _tokenize_one(self, task: str) -> tuple[list[int], list[int]]:
        """Tokenised once per distinct instruction (cached); a truncation is logged once per instruction."""
        if task not in self._token_cache:
            c = self.config
            text = task if c.task_segment is None else task.split("@")[c.task_segment]
            if not text.strip() and c.default_task:
                text = c.default_task
            if not text.strip():
                raise ValueError(
                    f"empty instruction (task={task!r}); SimVLA is language-conditioned: give the "
                    "dataset/env an instruction or set --policy.default_task"
                )
            # One call: the first row is the padded/truncated encoding, any further row is what was cut off.
            enc = self.tokenizer(
                text,
                padding="max_length",
                truncation=True,
                max_length=c.tokenizer_max_length,
                return_overflowing_tokens=True,
            )
            if len(enc["input_ids"]) > 1:
                logger.warning(
                    "instruction %r is longer than tokenizer_max_length=%d tokens and was truncated",
                    text,
                    c.tokenizer_max_length,
                )
            self._token_cache[task] = (enc["input_ids"][0], enc["attention_mask"][0])
        return self._token_cache[task]


def check_finite(name: str, x: Tensor) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf; check the sensor data / dataset frames")
