"""Model inputs from a LeRobot batch: every check a batch must pass, then the views and the text.

The processors hand the policy normalised state/action and float images in [0, 1] at any size. Resizing,
image normalisation and tokenisation happen inside the policy, so train and eval share one code path, and
the tokenizer travels in the checkpoint (vlm/) instead of being fetched from the base VLM. A bad batch fails
here with a message that names the key and the fix, before any compute. What a batch *is* (keys, shapes,
dtypes) is checked on the host for free; what its values are (NaN, the pixel range) is computed on the
device and read back once per batch (`check_values`), so a GPU stalls once per chunk, not once per check.
"""

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from .configuration_simvla import SimVLAConfig

logger = logging.getLogger(__name__)
PIXEL_TOLERANCE = 1e-3  # resampling may overshoot [0, 1] by rounding; 0-255 pixels are far outside


@dataclass
class ModelInputs:
    views: tuple[Tensor | None, ...]  # per view slot (config.views): (B, 3, H, W) in [0, 1]; None = blank
    image_mask: Tensor | None  # (B, V) True = a real view; None = every view is real
    input_ids: Tensor  # (B, L) instruction tokens, padded to L = tokenizer_max_length
    text_mask: Tensor | None  # (B, L) True = a real token; None = pads attended too (mask_padding=False)
    state: Tensor  # (B, d_s) normalised proprio
    actions: Tensor | None = None  # training target (B, H, d_a), normalised; None at inference
    action_is_pad: Tensor | None = None  # (B, H) True past the episode end; None = no padding


class InputPreparer:
    def __init__(self, config: SimVLAConfig, tokenizer):
        self.config, self.tokenizer = config, tokenizer
        self._token_cache: dict[str, tuple[list[int], list[int]]] = {}
        self._batch_tokens: tuple = (None, None, None)  # (tasks and device, ids, mask) of the last batch

    def __call__(self, batch: dict, targets: bool = False) -> ModelInputs:
        """`targets` (training): the action chunk too, its values read back with the observation's, once."""
        state = self._state(batch)
        b, c = state.shape[0], self.config
        self._check_cameras(batch)
        given = {key: self._view(key, batch[key], b) for key in c.views if key in batch}
        actions, is_pad = self._actions(batch, b) if targets else (None, None)
        check_values({c.state_key: state} | ({"action": actions} if targets else {}), given)
        if c.authors_resize_via is not None:
            given = {k: authors_pixel_path(v, c.authors_resize_via, c.image_size) for k, v in given.items()}
        views = [given.get(key) for key in c.views]  # None: a blank slot
        image_mask = None
        if None in views:  # made on the device (no host data to copy): False in the blank slots
            image_mask = state.new_ones(b, len(views), dtype=torch.bool)
            for i in (i for i, v in enumerate(views) if v is None):
                image_mask[:, i] = False
        input_ids, text_mask = self._tokenize(batch.get("task"), b, state.device)
        text_mask = text_mask if c.mask_padding else None
        return ModelInputs(tuple(views), image_mask, input_ids, text_mask, state, actions, is_pad)

    def _actions(self, batch: dict, batch_size: int) -> tuple[Tensor, Tensor | None]:
        """The training target: normalised action chunk (B, H, d_a) and its padding mask (B, H) or None."""
        if "action" not in batch:
            raise KeyError(f"batch has no 'action' (the training target); keys: {sorted(batch)}")
        actions = float_tensor("action", batch["action"])
        expected = (batch_size, self.config.chunk_size, self.config.action_dim)
        if tuple(actions.shape) != expected:
            raise ValueError(
                f"batch['action'] has shape {tuple(actions.shape)}, expected {expected} = (batch size of the "
                "observation, chunk_size, action dim of the checkpoint's features)"
            )
        is_pad = batch.get("action_is_pad")
        if is_pad is not None and (not isinstance(is_pad, Tensor) or tuple(is_pad.shape) != expected[:2]):
            shape = tuple(is_pad.shape) if isinstance(is_pad, Tensor) else type(is_pad).__name__
            raise ValueError(
                f"batch['action_is_pad'] has shape {shape}, expected {expected[:2]} = (batch, "
                "chunk_size): one flag per action of the chunk, True past the episode end"
            )
        return actions, is_pad

    def _state(self, batch: dict) -> Tensor:
        key = self.config.state_key
        if key not in batch:
            raise KeyError(f"batch has no {key!r}; keys: {sorted(batch)}")
        state = float_tensor(key, batch[key])
        if state.dim() != 2 or state.shape[1] != self.config.state_dim:
            raise ValueError(
                f"{key} has shape {tuple(state.shape)}, expected (B, {self.config.state_dim}) as in "
                "the checkpoint's input features"
            )
        return state

    def _check_cameras(self, batch: dict) -> None:
        """Every camera key of the batch is one the policy knows, and enough of its cameras are present."""
        known = self.config.image_features  # every camera input feature, used by the policy or not
        cameras_given = [k for k in batch if k.startswith("observation.image") and not k.endswith("_is_pad")]
        unknown = sorted(k for k in cameras_given if k not in known)
        if unknown:
            raise KeyError(
                f"unknown camera(s) {unknown}: this policy was trained with {sorted(known)}. Map names "
                'with --rename_map=\'{"<env key>": "<policy key>"}\' or drop the extra camera'
            )
        cameras = self.config.cameras
        absent = [c for c in cameras if c not in batch]
        if len(absent) > self.config.empty_cameras or len(absent) == len(cameras):
            given = sorted(k for k in batch if k.startswith("observation.image"))
            allow = (
                "at least one camera must be present"
                if len(absent) == len(cameras)
                else f"or train with --policy.empty_cameras={len(absent)} to let that many views be absent"
            )
            raise KeyError(
                f"camera(s) {absent} expected by the policy are missing from the observation (cameras "
                f'present: {given}). Map names with --rename_map=\'{{"<env key>": "{absent[0]}"}}\', {allow}'
            )

    def _view(self, key: str, image, batch_size: int) -> Tensor:
        img = float_tensor(key, image)
        if img.dim() != 4 or img.shape[1] != 3:
            raise ValueError(f"{key} must be a float (B, 3, H, W) image in [0, 1], got {tuple(img.shape)}")
        if img.shape[0] != batch_size:
            raise ValueError(f"{key} has batch size {img.shape[0]}, state has {batch_size}")
        return img

    def _tokenize(self, tasks, batch_size: int, device) -> tuple[Tensor, Tensor]:
        if tasks is None and self.config.default_task:
            tasks = self.config.default_task
        if tasks is None:
            raise KeyError(
                "batch has no 'task' (the instruction); LeRobot datasets and envs provide it, or set "
                "--policy.default_task"
            )
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if len(tasks) != batch_size:
            raise ValueError(f"got {len(tasks)} task strings for a batch of {batch_size}")
        not_text = next((i for i, t in enumerate(tasks) if not isinstance(t, str)), None)
        if not_text is not None:
            raise ValueError(
                f"task[{not_text}] is {tasks[not_text]!r}, not a string: every sample needs its instruction "
                "(for samples that have none, pass --policy.default_task's text in their place)"
            )
        key = (tuple(tasks), device)
        if self._batch_tokens[0] != key:  # a new instruction: the ids go to the device once, not every chunk
            ids, masks = zip(*(self._tokenize_one(t) for t in tasks), strict=True)
            ids, masks = (
                torch.tensor(ids, device=device),
                torch.tensor(masks, device=device, dtype=torch.bool),
            )
            self._batch_tokens = (key, ids, masks)
        return self._batch_tokens[1:]

    def _tokenize_one(self, task: str) -> tuple[list[int], list[int]]:
        """Tokenised once per distinct instruction (cached); a truncation is logged once per instruction."""
        if task not in self._token_cache:
            c = self.config
            segments = task.split("@")
            if c.task_segment is not None and not -len(segments) <= c.task_segment < len(segments):
                raise ValueError(
                    f"task_segment={c.task_segment} is out of range for task {task!r}, which has "
                    f"{len(segments)} '@'-separated segment(s): use e.g. -1 for the last"
                )
            text = task if c.task_segment is None else segments[c.task_segment]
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


def image_stats(config: SimVLAConfig) -> tuple[Tensor, Tensor]:
    """The image mean and std of the config as (1, 1, 3, 1, 1) float32 tensors (the model keeps them on its
    device: SimVLA.constants)."""
    return tuple(
        torch.tensor(v, dtype=torch.float32).view(1, 1, 3, 1, 1)
        for v in (config.image_mean, config.image_std)
    )


def views_to_pixels(
    views: tuple[Tensor | None, ...], config: SimVLAConfig, mean: Tensor, std: Tensor
) -> Tensor:
    """(B, V, 3, S, S) VLM input: each view resized to image_size, a blank slot all zeros, then the image
    `mean` / `std` (1, 1, 3, 1, 1). Runs inside the model (and its compiled graph), on the device."""
    size = (config.image_size, config.image_size)

    def resize(v: Tensor) -> Tensor:
        if v.shape[-2:] == size:
            return v
        mode = config.resize_interpolation
        return F.interpolate(v, size=size, mode=mode, antialias=True, align_corners=False)

    shown = next(v for v in views if v is not None)
    blank = shown.new_zeros(shown.shape[0], 3, *size)
    images = torch.stack([blank if v is None else resize(v) for v in views], dim=1)
    return (images - mean) / std


def check_values(values: dict[str, Tensor], images: dict[str, Tensor]) -> None:
    """No NaN or inf in any tensor, images in [0, 1]: one device-side result, read on the host once."""
    checks = [~torch.isfinite(x).all() for x in (*values.values(), *images.values())]
    checks += [(x.amin() < -PIXEL_TOLERANCE) | (x.amax() > 1 + PIXEL_TOLERANCE) for x in images.values()]
    if not torch.stack(checks).any():  # the one host sync
        return
    for name, x in {**values, **images}.items():  # something is wrong: find it (more syncs, but only now)
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; check the sensor data / dataset frames")
    for name, img in images.items():
        lo, hi = img.aminmax()
        if lo < -PIXEL_TOLERANCE or hi > 1 + PIXEL_TOLERANCE:
            raise ValueError(
                f"{name} has values in [{lo:.3g}, {hi:.3g}], expected [0, 1]: divide 0-255 pixels by 255; "
                "normalisation happens inside the policy (LeRobot's processors deliver [0, 1])"
            )


def authors_pixel_path(images: Tensor, via: int, size: int) -> Tensor:
    """(B, 3, H, W) in [0, 1] → (B, 3, size, size) as the authors' LIBERO serving makes it: back to the uint8
    frame, PIL bilinear to `via`, then to `size` (uint8 in between), exactly, with PIL itself."""
    out = []
    for frame in images:
        u8 = (frame.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
        pil = Image.fromarray(u8).resize((via, via), Image.BILINEAR).resize((size, size), Image.BILINEAR)
        out.append(torch.from_numpy(np.asarray(pil).copy()).permute(2, 0, 1))
    return torch.stack(out).to(images.device, torch.float32) / 255


def float_tensor(name: str, x) -> Tensor:
    """A float tensor as float32 (the model's dtype: float64/16 inputs are cast); else an error. Its values
    are checked by `check_values`."""
    if not isinstance(x, Tensor):
        raise ValueError(
            f"{name} is a {type(x).__name__}, not a torch.Tensor: send observations through the policy's "
            "preprocessor (lerobot.policies.factory.make_pre_post_processors): it converts and batches them"
        )
    if not x.is_floating_point():
        how = (
            "images as float (B, 3, H, W) in [0, 1]; from uint8 (B, H, W, 3) frames that is "
            "frames.permute(0, 3, 1, 2).float() / 255 (LeRobot's datasets and env observation processing "
            "do it; the saved preprocessor does not)"
            if x.dtype == torch.uint8
            else "convert it to float32"
        )
        raise ValueError(f"{name} has dtype {x.dtype}; SimVLA takes float tensors: {how}")
    return x.float()
