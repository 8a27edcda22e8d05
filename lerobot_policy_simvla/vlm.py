"""VLM encoders E_φ: camera views + instruction → fused tokens Z_t (paper §3.1), no LM head, no generation.

A backbone only has to turn (images, text ids) into a token sequence. Adding another Hugging Face VLM
means one more small class here and an entry in BACKBONES; the action head never changes.

What the VLM reads is made here too, inside the policy: the views resized and normalised (`views_to_pixels`,
on the device, inside the compiled graph) and the instruction tokenised (`InstructionTokens`), with the
tokenizer saved in every checkpoint (vlm/), so train and eval cannot preprocess differently.
"""

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor, nn
from transformers import (
    AutoConfig,
    AutoModel,
    AutoTokenizer,
    PretrainedConfig,
    PreTrainedModel,
    SiglipVisionModel,
)

logger = logging.getLogger(__name__)


class VLMBackbone(nn.Module):
    """Interface. `forward` takes normalised views (B, V, 3, S, S), a view mask (B, V_slots) (False = an empty
    view, masked out; None = every view is real), text ids (B, L) and a text mask (B, L) or None; it returns
    Z_t (B, N, D) and its mask (None = attend to every token). `shown`: the view slots the V views fill when
    some slots are empty for the whole batch (an empty camera, a missing one): those never reach the vision
    tower, and their tokens are zeros, masked out like any empty view's."""

    hidden_size: int
    patch_multiple: int  # image side must be a multiple of this
    max_image_size: int | None = None
    # Its transformer-layer classes, FSDP2's wrap units (the names of each variant; those present are used).
    # Not transformers' `_no_split_modules`: Idefics3's names attention modules and a missing decoder layer.
    layer_classes: tuple[str, ...] = ()
    # Its modules with no pretrained value, which LoRA must train fully (PEFT's modules_to_save), not adapt.
    fully_trained: tuple[str, ...] = ()

    @classmethod
    def load(cls, source, hf_config, load_weights: bool, tokenizer) -> tuple["VLMBackbone", PretrainedConfig]:
        """The backbone of `source` (`load_backbone`) and the config a checkpoint saves to rebuild it; a VLM
        embeds text with its own table, so the tokenizer only sizes a backbone without one."""
        model = AutoModel.from_pretrained(source) if load_weights else AutoModel.from_config(hf_config)
        return cls(model), hf_config

    def view_tokens(self, pixels: torch.Tensor) -> torch.Tensor:  # (N, 3, S, S) -> (N, T, D)
        raise NotImplementedError

    def text_embeddings(self, input_ids: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def fuse(self, embeds: torch.Tensor, token_mask: torch.Tensor | None) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, images, image_mask, input_ids, text_mask, shown: tuple[int, ...] | None = None):
        b, v = images.shape[:2]
        views = self.view_tokens(images.flatten(0, 1))  # (B·V, T, D): T tokens per view
        tokens_per_view, width = views.shape[1:]
        views = views.reshape(b, v, tokens_per_view, width)
        if shown is not None:  # the empty slots' tokens: zeros, which their mask keeps from every other token
            slots = views.new_zeros(b, image_mask.shape[1], tokens_per_view, width)
            slots[:, list(shown)] = views
            views, v = slots, image_mask.shape[1]
        views = views.reshape(b, v * tokens_per_view, width)  # (B, V·T, D)
        token_mask = None
        if text_mask is not None or image_mask is not None:  # padded text, or empty views
            text_mask = torch.ones_like(input_ids, dtype=torch.bool) if text_mask is None else text_mask
            image_mask = images.new_ones(b, v, dtype=torch.bool) if image_mask is None else image_mask
            token_mask = torch.cat([image_mask.repeat_interleave(tokens_per_view, dim=1), text_mask], dim=1)
        embeds = torch.cat([views, self.text_embeddings(input_ids).to(views.dtype)], dim=1)  # (B, V·T + L, D)
        return self.fuse(embeds, token_mask), token_mask

    def enable_gradient_checkpointing(self) -> None:
        """Let every Hugging Face sub-model that supports it recompute its layers in backward."""
        for m in self.modules():
            if isinstance(m, PreTrainedModel) and m.supports_gradient_checkpointing:
                m.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})

    def check_image_size(self, size: int) -> None:
        m = self.patch_multiple
        if size % m:
            raise ValueError(
                f"image_size {size} is not a multiple of {m} (patch size × pixel "
                f"shuffle of this backbone): use e.g. {max(size // m * m, m)}"
            )
        if self.max_image_size is not None and size > self.max_image_size:
            raise ValueError(f"image_size {size} exceeds the backbone's maximum {self.max_image_size}")


class SmolVLMBackbone(VLMBackbone):
    """Idefics3 / SmolVLM: SigLIP per view → pixel-shuffle connector → [views | text] through the LM.
    Z_t is the LM's last hidden state (after its final norm) over all tokens, as in the authors' code; the LM
    stays causal, so with right-padded text the pads change only their own positions."""

    layer_classes = ("Idefics3EncoderLayer", "SmolVLMEncoderLayer", "LlamaDecoderLayer")

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model  # Idefics3Model / SmolVLMModel: vision_model, connector, text_model
        vc = model.config.vision_config
        self.hidden_size = model.config.text_config.hidden_size
        self.patch_multiple = vc.patch_size * model.config.scale_factor
        self.max_image_size = vc.image_size

    def view_tokens(self, pixels):
        vision = self.model.vision_model
        embeddings = vision.embeddings
        pixels = pixels.to(embeddings.patch_embedding.weight.dtype)
        x = embeddings.patch_embedding(pixels).flatten(2).transpose(1, 2)  # (N, side², D)
        x = x + embeddings.position_embedding(full_image_positions(embeddings, pixels))
        feats = vision.post_layernorm(vision.encoder(inputs_embeds=x).last_hidden_state)
        return self.model.connector(feats)

    def text_embeddings(self, input_ids):
        return self.model.text_model.get_input_embeddings()(input_ids)

    def fuse(self, embeds, token_mask):
        return self.model.text_model(
            inputs_embeds=embeds, attention_mask=token_mask, use_cache=False
        ).last_hidden_state


def full_image_positions(embeddings: nn.Module, pixels: torch.Tensor) -> torch.Tensor:
    """The position ids Idefics3's vision embeddings give the patches of an unpadded image (its formula: the
    patch grid bucketed onto the grid of the model's full image size, at the pixels' dtype), without its
    boolean-mask indexing, which would stop a compiled graph and read the mask on the host."""
    side, grid = pixels.shape[-1] // embeddings.patch_size, embeddings.num_patches_per_side
    device = pixels.device
    boundaries = torch.arange(1 / grid, 1.0, 1 / grid, device=device)
    step = 1.0 / torch.full((), float(side), device=device)  # a fill on the device, no host copy
    coords = (torch.arange(side, device=device, dtype=torch.float32) * step).clamp(max=1.0 - 1e-6)
    buckets = torch.bucketize(coords.to(pixels.dtype), boundaries, right=True)
    return (buckets[:, None] * grid + buckets[None, :]).flatten()  # (side²,), row-major like the patches


class Florence2Backbone(VLMBackbone):
    """Florence-2: DaViT + projector per view → [views | text] through the BART encoder; decoder dropped."""

    layer_classes = ("Florence2VisionBlock", "BartEncoderLayer")

    def __init__(self, model: nn.Module):
        super().__init__()
        self.vision_tower, self.projector = model.vision_tower, model.multi_modal_projector
        self.encoder = model.language_model.get_encoder()
        self.hidden_size = model.config.text_config.d_model
        self.patch_multiple = 32  # DaViT downsamples ×32

    def view_tokens(self, pixels):
        dtype = self.projector.image_projection.weight.dtype
        return self.projector(self.vision_tower(pixels.to(dtype)).last_hidden_state)

    def text_embeddings(self, input_ids):
        return self.encoder.embed_tokens(input_ids)

    def fuse(self, embeds, token_mask):
        return self.encoder(inputs_embeds=embeds, attention_mask=token_mask).last_hidden_state


class SigLIPBackbone(VLMBackbone):
    """SimVLA 2.0's encoder: no language model. A SigLIP vision tower (its pooling head dropped) gives each
    view its patch tokens (`last_hidden_state`, position embeddings interpolated for other sizes); the
    instruction's tokens are a randomly initialised embedding at the tower's width (PyTorch's N(0, 1)),
    trained with the rest. Z_t is their concatenation: nothing mixes them before the action head."""

    layer_classes = ("SiglipEncoderLayer",)
    fully_trained = ("text_embedding",)  # random init: nothing pretrained for a low-rank update to adapt

    def __init__(self, tower: nn.Module, vocab_size: int):
        super().__init__()
        self.vision_model = tower  # SiglipVisionModel without its head
        self.hidden_size = tower.config.hidden_size
        self.patch_multiple = tower.config.patch_size  # any multiple: the positions are interpolated
        self.text_embedding = nn.Embedding(vocab_size, self.hidden_size)

    @classmethod
    def load(cls, source, hf_config, load_weights, tokenizer):
        """The vision part of a full SigLIP (text and vision) or of a vision-only folder; the saved config is
        the vision config alone, without the head, so a checkpoint rebuilds just the tower."""
        config = hf_config.vision_config if hasattr(hf_config, "vision_config") else hf_config
        config.vision_use_head = False
        tower = SiglipVisionModel.from_pretrained(source, config=config) if load_weights else None
        return cls(tower or SiglipVisionModel(config), len(tokenizer)), config

    def view_tokens(self, pixels):
        pixels = pixels.to(self.vision_model.get_input_embeddings().weight.dtype)
        return self.vision_model(pixel_values=pixels, interpolate_pos_encoding=True).last_hidden_state

    def text_embeddings(self, input_ids):
        return self.text_embedding(input_ids)

    def forward(self, images, image_mask, input_ids, text_mask, shown: tuple[int, ...] | None = None):
        """Only real views enter the sequence: [their tokens in slot order | the text's]. A slot empty for the
        whole batch (`shown` leaves it out) adds no token; a LeRobot batch never lacks a view in some samples
        only. The mask exists only with the text mask (mask_padding): pads are attended otherwise."""
        b = images.shape[0]
        views = self.view_tokens(images.flatten(0, 1))  # (B·V, T, D)
        views = views.reshape(b, -1, views.shape[-1])  # (B, V·T, D)
        token_mask = None
        if text_mask is not None:
            token_mask = torch.cat([text_mask.new_ones(b, views.shape[1]), text_mask], dim=1)
        return torch.cat([views, self.text_embeddings(input_ids).to(views.dtype)], dim=1), token_mask


BACKBONES = {
    "idefics3": SmolVLMBackbone,
    "smolvlm": SmolVLMBackbone,
    "florence2": Florence2Backbone,
    "siglip": SigLIPBackbone,  # a full SigLIP (SigLIP 2's fixed-resolution checkpoints are this type too)
    "siglip_vision_model": SigLIPBackbone,
}


def load_backbone(
    source: str | Path, load_weights: bool, tokenizer=None
) -> tuple[VLMBackbone, PretrainedConfig]:
    """Build the backbone from a hub id or a directory: pretrained weights, or random init from its config.
    Returns it with the config a checkpoint saves (vlm/) to rebuild it. `tokenizer`: the instruction's, which
    sizes the text embedding of a backbone without a language model."""
    hf_config = AutoConfig.from_pretrained(source)
    if hf_config.model_type not in BACKBONES:
        raise ValueError(
            f"VLM {source!r} has model_type {hf_config.model_type!r}; supported: {sorted(BACKBONES)}. "
            "Add a VLMBackbone subclass in lerobot_policy_simvla/vlm.py to use another VLM"
        )
    return BACKBONES[hf_config.model_type].load(source, hf_config, load_weights, tokenizer)


def load_tokenizer(source: str | Path, padding_side: str):
    """The tokenizer of `source`, padding on `padding_side` (the config's tokenizer_padding_side, the side the
    checkpoint trained with) whatever its tokenizer_config.json says; a re-save writes that side."""
    tokenizer = AutoTokenizer.from_pretrained(source)
    tokenizer.padding_side = padding_side
    if tokenizer.pad_token_id is None:
        raise ValueError(
            f"tokenizer of {source!r} has no pad token; SimVLA pads instructions to a fixed length"
        )
    return tokenizer


class InstructionTokens:
    """Instructions → (ids, mask) (B, L) on the device: each distinct instruction is tokenised once, and a
    batch of them goes to the device once, so the chunks of an episode copy nothing from the host.
    `texts(tasks, batch_size)` turns a batch's task field into one instruction text per sample: the caller's
    rules and checks (the policy's: checks.py), run once per distinct task field."""

    def __init__(self, tokenizer, max_length: int, texts: Callable[[object, int], list[str]]):
        self.tokenizer, self.max_length, self.texts = tokenizer, max_length, texts
        self._encoded: dict[str, tuple[list[int], list[int]]] = {}
        self._last: tuple = (None, None, None)  # (tasks, batch size, device), ids, mask of the last batch

    def __call__(self, tasks, batch_size: int, device) -> tuple[Tensor, Tensor]:
        key = (tasks if tasks is None or isinstance(tasks, str) else tuple(tasks), batch_size, device)
        if self._last[0] != key:
            ids, masks = zip(*[self.encode(t) for t in self.texts(tasks, batch_size)], strict=True)
            ids = torch.tensor(ids, device=device)
            self._last = (key, ids, torch.tensor(masks, device=device, dtype=torch.bool))
        return self._last[1], self._last[2]

    def encode(self, text: str) -> tuple[list[int], list[int]]:
        """One instruction padded or truncated to max_length tokens (a truncation is logged once)."""
        if text not in self._encoded:
            # One call: the first row is the padded/truncated encoding, any further row is what was cut off.
            enc = self.tokenizer(
                text,
                padding="max_length",
                truncation=True,
                max_length=self.max_length,
                return_overflowing_tokens=True,
            )
            if len(enc["input_ids"]) > 1:
                logger.warning(
                    "instruction %r is longer than tokenizer_max_length=%d tokens and was truncated",
                    text,
                    self.max_length,
                )
            self._encoded[text] = (enc["input_ids"][0], enc["attention_mask"][0])
        return self._encoded[text]


def image_stats(config) -> tuple[Tensor, Tensor]:
    """The image mean and std of the config as (1, 1, 3, 1, 1) float32 tensors (the model keeps them on its
    device: SimVLA.constants)."""
    return tuple(
        torch.tensor(v, dtype=torch.float32).view(1, 1, 3, 1, 1)
        for v in (config.image_mean, config.image_std)
    )


def views_to_pixels(views: list[Tensor], config, mean: Tensor, std: Tensor) -> Tensor:
    """(B, V, 3, S, S) VLM input: each view resized to image_size, then the image `mean` / `std`
    (1, 1, 3, 1, 1). Runs inside the model (and its compiled graph), on the device."""
    size, mode = (config.image_size, config.image_size), config.resize_interpolation
    resized = [
        v
        if v.shape[-2:] == size
        else F.interpolate(v, size=size, mode=mode, antialias=True, align_corners=False)
        for v in views
    ]
    return (torch.stack(resized, dim=1) - mean) / std


def authors_pixel_path(images: Tensor, via: int, size: int) -> Tensor:
    """(B, 3, H, W) in [0, 1] → (B, 3, size, size) as the authors' LIBERO serving makes it: back to the uint8
    frame, PIL bilinear to `via`, then to `size` (uint8 in between), exactly, with PIL itself."""
    out = []
    for frame in images:
        u8 = (frame.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
        pil = Image.fromarray(u8).resize((via, via), Image.BILINEAR).resize((size, size), Image.BILINEAR)
        out.append(torch.from_numpy(np.asarray(pil).copy()).permute(2, 0, 1))
    return torch.stack(out).to(images.device, torch.float32) / 255
