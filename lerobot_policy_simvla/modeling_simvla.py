"""SimVLA (paper §3): a VLM encodes the observation once, a small action transformer denoises an action chunk.

`SimVLA` is the model, a plain nn.Module whose methods read top to bottom as the paper does:
    observe         camera views + instruction → Z_t (the VLM, vlm.py) → the head's per-chunk context
    loss            flow-matching regression of ε − x at a random t (flow_matching.py)
    sample_actions  observe once, then Euler steps over the head's velocity (action_head.py); the
                    tensors-to-actions function, one graph under torch.compile
`SimVLAPolicy` is the thin LeRobot wrapper around it: a batch checked (checks.py) and turned into the model's
inputs (`prepare_inputs`), the receding-horizon action queue, optimizer groups, the training schedule
(training_schedule.py), checkpoint I/O (checkpoint.py).
"""

import copy
import logging
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from torch import Tensor, nn

from . import flow_matching as fm
from .action_head import ActionHead, ObservationContext
from .action_layout import read_layouts, split
from .checkpoint import (
    add_simvla_card_section,
    checkpoint_vlm_dir,
    load_config,
    load_weights,
    resolve_checkpoint_dir,
    vlm_dir_of,
)
from .checks import (
    batch_layout,
    check_batch,
    check_config,
    check_noise,
    check_same_model,
    check_tasks,
    check_values,
    instruction_text,
)
from .compat import RolloutCompileGuard, class_with_wrap_units, install_lerobot_patches, save_base_policy
from .configuration_simvla import SimVLAConfig
from .cuda_graph import CUDAGraphed
from .embodiment import plan_fine_tune
from .onnx_runtime import OnnxChunk, runtime_not_loaded
from .precision import inference_weights_bf16, probe_hardware
from .processor_simvla import check_saved_processors
from .training_schedule import TrainingSchedule
from .vlm import (
    InstructionTokens,
    VLMBackbone,
    authors_pixel_path,
    image_stats,
    load_backbone,
    load_tokenizer,
    views_to_pixels,
)

logger = logging.getLogger(__name__)
# LoRA defaults (lerobot-train --peft.method_type=LORA): adapters on every attention projection of the VLM's
# language/fusion model (its vision tower stays frozen) and of the action head; the modules that map to and
# from a robot's action/state space and the VLM→head projection train fully, as a new embodiment needs, and
# so do the backbone's modules with no pretrained value (VLMBackbone.fully_trained: SigLIP's text embedding).
PEFT_TARGET_MODULES = (
    r"model\.vlm\.(?!.*vision).*\.self_attn\.(q|k|v|o|out)_proj"
    r"|model\.head\.blocks\.\d+\.(attn|cross_attn)\.(qkv|q|kv|proj)"
)
PEFT_FULLY_TRAINED = ["action_encoder", "action_decoder", "context_proj"]


def head_from_config(config: SimVLAConfig, context_dim: int) -> ActionHead:
    """The action head the config describes, reading Z_t of width `context_dim`."""
    return ActionHead(
        action_dim=config.action_dim,
        state_dim=config.state_dim,
        context_dim=context_dim,
        chunk_size=config.chunk_size,
        hidden_size=config.head_dims[0],
        depth=config.head_dims[1],
        num_heads=config.head_dims[2],
        mlp_ratio=config.head_mlp_ratio,
        dropout=config.head_dropout,
        time_dim=config.head_time_dim,
        max_len=config.head_max_len,
        conditioning=config.conditioning,
        prefix_cache=config.prefix_cache,
    )


@dataclass
class ModelInputs:
    """A checked batch, as the model reads it (`SimVLAPolicy.prepare_inputs`)."""

    views: tuple[Tensor | None, ...]  # per view slot (config.view_keys): (B, 3, H, W) in [0, 1]; None = empty
    image_mask: Tensor | None  # (B, V) True = a real view; None = every view is real
    input_ids: Tensor  # (B, L) instruction tokens, padded to L = tokenizer_max_length
    text_mask: Tensor | None  # (B, L) True = a real token; None = pads attended too (mask_padding=False)
    state: Tensor  # (B, d_s) normalised proprio
    actions: Tensor | None = None  # training target (B, H, d_a), normalised; None at inference
    action_is_pad: Tensor | None = None  # (B, H) True past the episode end; None = no padding


class DeviceConstants(nn.Module):
    """The predict path's constants as non-persistent buffers (never in a checkpoint): made once, they follow
    `.to(device)`, so no chunk copies them from the host, but keep float32 under `.to(bfloat16)` (bf16
    inference casts the weights; the Euler times and the image statistics stay exact)."""

    def __init__(self, **values: Tensor):
        super().__init__()
        for name, value in values.items():
            self.register_buffer(name, value, persistent=False)

    def _apply(self, fn, recurse=True):
        for name, buf in self._buffers.items():
            self._buffers[name] = buf.to(fn(buf).device)  # the device of fn's result, never its dtype
        return self


class SimVLA(nn.Module):
    """VLM encoder E_φ + action head v_θ, trained by flow matching (§3.1) and sampled with Euler steps."""

    def __init__(self, config: SimVLAConfig, vlm: VLMBackbone):
        super().__init__()
        self.config = config
        self.vlm = vlm
        self.head = head_from_config(config, context_dim=vlm.hidden_size)
        dt = -1.0 / config.num_inference_steps
        mean, std = image_stats(config)
        self.constants = DeviceConstants(
            image_mean=mean,
            image_std=std,
            euler_times=torch.tensor([1.0 + k * dt for k in range(config.num_inference_steps)]),  # 1 … −dt
        )
        if config.freeze_vlm:
            vlm.requires_grad_(False)
        if config.gradient_checkpointing:
            vlm.enable_gradient_checkpointing()
            self.head.gradient_checkpointing = True
        # What each Euler step of a predicted chunk calls: the head's velocity, or its CUDA-graph replay.
        self.step_velocity = (
            CUDAGraphed(self.head.velocity, self.head) if config.cuda_graph else self.head.velocity
        )

    def observe(self, inputs: ModelInputs) -> ObservationContext:
        """Once per chunk: the views resized and normalised, Z_t from the VLM, then the head's context. The
        VLM keeps activations for backward only if some VLM weight trains."""
        c, views = self.constants, inputs.views
        shown = tuple(i for i, view in enumerate(views) if view is not None)  # empty slots: no vision tower
        images = views_to_pixels([views[i] for i in shown], self.config, c.image_mean, c.image_std)
        slots = None if len(shown) == len(views) else shown
        vlm_trains = torch.is_grad_enabled() and any(p.requires_grad for p in self.vlm.parameters())
        with torch.set_grad_enabled(vlm_trains):
            z, token_mask = self.vlm(images, inputs.image_mask, inputs.input_ids, inputs.text_mask, slots)
        return self.head.observe(z, token_mask, inputs.state)  # z (B, N, D_vlm) → head context

    def loss(
        self, inputs: ModelInputs, actions: Tensor, is_pad: Tensor | None, reduction: str = "mean"
    ) -> Tensor:
        """x_t = t·ε + (1 − t)·x at t ~ Beta(α, 1); regress v_θ(x_t, o_t, t) onto ε − x, masked by is_pad."""
        ctx = self.observe(inputs)
        noise = torch.randn_like(actions)  # (B, H, d_a)
        t = fm.sample_time(
            actions.shape[0],
            alpha=self.config.time_beta_alpha,
            t_min=self.config.time_min,
            device=actions.device,
        )  # (B,)
        v = self.head.velocity(ctx, fm.interpolate(actions, noise, t), t)
        return fm.masked_mse(v, fm.target_velocity(actions, noise), is_pad, reduction)

    def sample_actions(self, inputs: ModelInputs, noise: Tensor, observe=None, velocity=None, **rtc):
        """Observe once, then Euler steps x ← x + dt·v(x, t) from noise (B, H, d_a) at t = 1 to normalised
        actions at t = 0, dt = −1/steps. The times are a device constant: no step copies one from the host.
        `observe`, `velocity`: the model's own, or under runtime='onnxruntime' the exported graphs'
        (onnx_runtime.OnnxChunk), which so run in this same loop.
        `rtc`: LeRobot's Real-Time Chunking arguments; with an RTC processor, LeRobot's euler_integrate runs
        the steps (its guidance toward the previous chunk's leftover assumes the same flow convention)."""
        velocity = velocity or self.step_velocity
        ctx = (observe or self.observe)(inputs)
        if rtc:
            step = lambda x, t: velocity(ctx, x, t)  # noqa: E731
            return euler_integrate(step, noise, self.config.num_inference_steps, **rtc)
        x, dt = noise, -1.0 / self.config.num_inference_steps
        for t in self.constants.euler_times:
            x = x + dt * velocity(ctx, x, t.expand(x.shape[0]))
        return x


def fsdp_wrap_units(model: SimVLA) -> list[str]:
    """FSDP2 wrap units (class names) of this model: the backbone's transformer layers that it really
    contains (accelerate refuses a name the model lacks) and the action head's blocks."""
    present = {type(m).__name__ for m in model.modules()}
    return sorted(
        {*model.vlm.layer_classes} & present | {type(block).__name__ for block in model.head.blocks}
    )


class SimVLAPolicy(RolloutCompileGuard, PreTrainedPolicy):
    config_class = SimVLAConfig
    name = "simvla"

    def __init__(self, config: SimVLAConfig, vlm_dir: str | Path | None = None, dataset_meta=None, **kwargs):
        """`vlm_dir`: a checkpoint's vlm/ folder; the architecture comes from there and the weights from
        the checkpoint, so nothing is downloaded. Without it, `config.vlm_model_name` is loaded.
        `dataset_meta` (passed by lerobot-train): a merged dataset's key layout is recorded in the config."""
        super().__init__(config)
        # LeRobot main's model card gets SimVLA's section; this policy's training data is read by column
        install_lerobot_patches(dataset_meta, add_simvla_card_section)
        if dataset_meta is not None and config.action_layout is None:
            # None unless the dataset was merged by simvla-merge-keys
            layouts = read_layouts(dataset_meta.features) or {}
            config.action_layout = [list(kd) for kd in layouts["action"]] if "action" in layouts else None
        config.validate_features()
        vlm_dir = vlm_dir or checkpoint_vlm_dir(config)
        # a checkpoint's vlm/ holds both; else the config names them (one source for a VLM: its own tokenizer)
        tokenizer = load_tokenizer(vlm_dir or config.tokenizer_source, config.tokenizer_padding_side)
        vlm, self.vlm_config = load_backbone(
            vlm_dir or config.vlm_model_name, config.load_vlm_weights and vlm_dir is None, tokenizer
        )
        vlm.check_image_size(config.image_size)
        self.instruction_tokens = InstructionTokens(
            tokenizer,
            config.tokenizer_max_length,
            lambda tasks, n: [instruction_text(config, task) for task in check_tasks(config, tasks, n)],
        )
        self.model = SimVLA(config, vlm)
        # Every save of this config (the policy's, LeRobot main's DCP-only and PEFT checkpoints) writes vlm/.
        config.vlm_config_and_tokenizer = (self.vlm_config, self.instruction_tokens.tokenizer)
        # Read once: the config's derived values do not change after the policy is built.
        self.view_keys, self.chunk_shape = config.view_keys, (config.chunk_size, config.action_dim)
        self._checked_layout = None  # the last batch layout check_batch passed
        class_with_wrap_units(self, fsdp_wrap_units(self.model))  # FSDP2's, read from the class (compat.py)
        # Training forward passes so far, saved with the weights: it drives the training schedule (the freeze
        # window, the per-step seed), so a resumed run continues the same trajectory.
        self.register_buffer("training_forward_passes", torch.zeros((), dtype=torch.long))
        self.schedule = TrainingSchedule(self)  # precision, freeze window, seeds (training_schedule.py)
        self.register_load_state_dict_post_hook(lambda policy, _: policy.schedule.reload())
        # bf16 inference (inference_bf16), decided here once by the same rule: where bf16 is native the
        # weights are cast for good (an fp32 state dict loaded next is rounded on the way in) and the policy
        # refuses to train or save; elsewhere they stay fp32.
        self.inference_only, said = inference_weights_bf16(
            config.inference_bf16, probe_hardware(config.device)
        )
        if said:
            logger.info(said)
        if self.inference_only:
            self.model.to(torch.bfloat16).requires_grad_(False)
        # The tensors-to-actions function; compile_model compiles it (inductor, static shapes), and frozen
        # (inference-only) weights become constants of the compiled code (inductor's `freezing`).
        self.sample_actions = self.model.sample_actions
        if config.compile_model:
            options = {"freezing": self.inference_only}
            self.sample_actions = torch.compile(self.sample_actions, dynamic=False, options=options)
        if config.runtime == "onnxruntime":  # from_pretrained puts the checkpoint's exported graphs here
            self.sample_actions = runtime_not_loaded
        self.init_rtc_processor()
        self.reset()

    # --- LeRobot API ---------------------------------------------------------------------------------
    def reset(self):
        """Called at every episode start: drop queued actions, re-seed the inference noise if seeded."""
        self._action_queue = deque(maxlen=self.config.n_action_steps)
        self._noise_generator = None  # created on first use, on the input's device

    def supports_rtc(self) -> bool:
        return True

    def init_rtc_processor(self):
        """lerobot-rollout --inference.type=rtc sets config.rtc_config on a loaded policy, then calls this."""
        check_config(self.config)  # its rules between fields include RTC's
        self.rtc_processor = RTCProcessor(self.config.rtc_config) if self.config.rtc_config else None

    def get_optim_params(self) -> list[dict]:
        """Everything at lr, except each prefix of `config.lr_multipliers` (the first that matches) at
        lr × its multiplier: SimVLA's VLM at vlm_lr_multiplier (T6); SimVLA 2.0's vision tower and text
        embedding at theirs."""
        multipliers = self.config.lr_multipliers  # {parameter-name prefix: multiplier}
        groups = {prefix: [] for prefix in [*multipliers, ""]}
        for name, p in self.named_parameters():
            if p.requires_grad:
                groups[next(prefix for prefix in groups if name.startswith(prefix))].append(p)
        self.schedule.optimizer_has_vlm_group = True
        lr = self.config.optimizer_lr
        rest = [{"params": groups.pop("")}]
        return rest + [{"params": ps, "lr": lr * multipliers[k]} for k, ps in groups.items() if ps]

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Flow-matching loss; in training, one step of the training schedule (precision, freeze window,
        per-step seed)."""
        self._refuse_if_inference_only("train")
        inputs = self.prepare_inputs(batch, targets=True)
        device = inputs.state.device
        with self.schedule.step(device) if self.training else self.schedule.precision.autocast(device):
            inputs = self.drop_instructions(inputs) if self.training else inputs
            loss = self.model.loss(inputs, inputs.actions, inputs.action_is_pad, reduction)
        return loss, {}

    def drop_instructions(self, inputs: ModelInputs) -> ModelInputs:
        """Language dropout (`language_dropout`, SimVLA 2.0's Bridge recipe): each sample's instruction
        becomes the empty one, the null conditioning, with that probability. Drawn from the training pass's
        seeded RNG (training_schedule.py), so a resumed run drops the same samples; at 0 nothing is drawn."""
        p, ids, mask = self.config.language_dropout, inputs.input_ids, inputs.text_mask
        if p == 0:
            return inputs
        empty = self.instruction_tokens.encode("")  # [CLS] [SEP] and pads, with BERT's tokenizer
        empty_ids, empty_mask = (torch.tensor(x, device=ids.device) for x in empty)
        drop = (torch.rand(ids.shape[0], device=ids.device) < p)[:, None]  # (B, 1)
        text_mask = None if mask is None else torch.where(drop, empty_mask.bool(), mask)
        return replace(inputs, input_ids=torch.where(drop, empty_ids, ids), text_mask=text_mask)

    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
        **kwargs,
    ) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions: the VLM runs once, then Euler steps in the head.
        With RTC enabled, the first `inference_delay` actions are guided onto `prev_chunk_left_over`
        (the previous chunk's unexecuted, normalised actions)."""
        inputs = self.prepare_inputs(batch)
        device, shape = inputs.state.device, (inputs.state.shape[0], *self.chunk_shape)
        if noise is None:
            noise = torch.randn(shape, device=device, generator=self._noise_source(device))
        else:
            check_noise(noise, shape)
        rtc = {}  # LeRobot's RTC arguments, when lerobot-rollout --inference.type=rtc attached its processor
        if self.rtc_processor is not None:
            rtc = {
                "rtc_processor": self.rtc_processor,
                "rtc_enabled": self.config.rtc_enabled,
                "inference_delay": inference_delay,
                "prev_chunk_left_over": prev_chunk_left_over,
                "execution_horizon": execution_horizon,
            }
        # no_grad inside the body, not as a decorator: mutmut (docs/mutation_testing.md) skips decorated code.
        # Under bf16 inference, autocast casts the fp32 inputs of the matmuls (noise, state, time embedding).
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.inference_only):
            actions = self.sample_actions(inputs, noise.float().to(device), **rtc)
        return actions.float()

    def prepare_inputs(self, batch: dict, targets: bool = False) -> ModelInputs:
        """A batch as the model's inputs. Its structure is checked once per layout (check_batch), its values
        on every batch, with the one host sync (check_values); `targets` (training): the action chunk too."""
        c = self.config
        layout = batch_layout(batch, targets)
        if layout != self._checked_layout:
            check_batch(c, batch, targets)
            self._checked_layout = layout
        state = batch[c.state_key].float()
        given = {key: batch[key].float() for key in self.view_keys if key in batch}
        actions = batch["action"].float() if targets else None
        check_values({c.state_key: state} | ({"action": actions} if targets else {}), given)
        if c.authors_resize_via is not None:
            given = {k: authors_pixel_path(v, c.authors_resize_via, c.image_size) for k, v in given.items()}
        views = [given.get(key) for key in self.view_keys]  # None: an empty slot (empty or missing camera)
        image_mask = None
        if None in views:  # made on the device (no host data to copy): False in the empty slots
            image_mask = state.new_ones(state.shape[0], len(views), dtype=torch.bool)
            for i in [i for i, v in enumerate(views) if v is None]:
                image_mask[:, i] = False
        input_ids, text_mask = self.instruction_tokens(batch.get("task"), state.shape[0], state.device)
        text_mask = text_mask if c.mask_padding else None
        is_pad = batch.get("action_is_pad") if targets else None
        return ModelInputs(tuple(views), image_mask, input_ids, text_mask, state, actions, is_pad)

    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """Receding horizon: predict a chunk, execute its first n_action_steps, then re-plan."""
        if self.config.rtc_enabled:
            raise ValueError(
                "select_action does not run Real-Time Chunking: RTC needs the previous chunk's leftover, "
                "which lerobot-rollout --inference.type=rtc passes to predict_action_chunk; disable "
                "rtc_config to use select_action"
            )
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))  # n_action_steps × (B, d_a)
        batch_size = batch[self.config.state_key].shape[0] if self.config.state_key in batch else None
        if batch_size is not None and batch_size != self._action_queue[0].shape[0]:
            raise ValueError(
                f"the batch size changed from {self._action_queue[0].shape[0]} to {batch_size} while actions "
                "of the previous chunk were queued: call policy.reset() when the set of environments changes"
            )
        return self._action_queue.popleft()

    def split_action(self, action: Tensor) -> dict[str, Tensor]:
        """(…, action_dim) → {dataset action key: (…, dim)} for a policy trained on a merged dataset."""
        return split(action, self.config.action_layout or [("action", self.config.action_dim)])

    def _noise_source(self, device) -> torch.Generator | None:
        """None: the global torch RNG (lerobot's --seed seeds it); noise_seed: the same noise each episode."""
        if self.config.noise_seed is not None and self._noise_generator is None:
            self._noise_generator = torch.Generator(device=device).manual_seed(self.config.noise_seed)
        return self._noise_generator

    def _refuse_if_inference_only(self, what: str) -> None:
        if self.inference_only:
            raise ValueError(
                f"this policy cannot {what}: it was built with inference_bf16=True, which casts the weights "
                "to bf16 for inference and drops the fp32 weights. Train and save with "
                "--policy.inference_bf16=false (bf16 training is --policy.dtype=bfloat16), and set it to "
                "true when you evaluate or deploy the checkpoint"
            )

    def _get_default_peft_targets(self) -> dict:
        fully_trained = [*PEFT_FULLY_TRAINED, *self.model.vlm.fully_trained]
        return {"target_modules": PEFT_TARGET_MODULES, "modules_to_save": fully_trained}

    # --- save / load -----------------------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, state_dict=None) -> None:
        """LeRobot's save (config.json with vlm/, model.safetensors); `state_dict`: LeRobot 0.6.1 only."""
        self._refuse_if_inference_only("save")
        save_base_policy(self, save_directory, state_dict)
        if isinstance(self.sample_actions, OnnxChunk):  # a push of an exported checkpoint carries onnx/
            self.sample_actions.copy_to(Path(save_directory))

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot 0.6.1's card method (main renders the card with a free function: compat.py)."""
        card = super().generate_model_card(
            dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta
        )
        return add_simvla_card_section(card, self.config, dataset_repo_id)

    @classmethod
    def from_pretrained(
        cls,
        pretrained_name_or_path,
        *,
        config: SimVLAConfig | None = None,
        strict: bool = True,
        revision: str | None = None,
        cache_dir=None,
        force_download: bool = False,
        local_files_only: bool = False,
        token=None,
        dataset_meta=None,
        **kwargs,
    ) -> "SimVLAPolicy":
        """Load a checkpoint dir or hub repo. Unlike LeRobot's default (strict=False, warnings), missing,
        unexpected or mis-shaped weights raise; pass strict=False to load partially on purpose.
        `dataset_meta` (lerobot-train --policy.path): a fine-tune, which may move the checkpoint onto another
        robot's state, action, cameras and chunk_size (embodiment.py); without it, the checkpoint must fit."""
        path = resolve_checkpoint_dir(
            pretrained_name_or_path,
            revision=revision,
            cache_dir=cache_dir,
            force_download=force_download,
            local_files_only=local_files_only,
            token=token,
        )
        # LeRobot's loaders pass the config they parsed (with the command line's overrides): `saved` is the
        # file's own, against which the config and a fine-tune are checked; its rename warnings were shown
        saved = load_config(path, warn_renames=config is None, expected=cls.name)
        config = config if config is not None else copy.deepcopy(saved)
        fine_tune = plan_fine_tune(config, saved, dataset_meta)
        check_same_model(config, saved, fine_tune is not None)
        check_saved_processors(path, saved)  # lerobot-eval loads them next, without any check of its own
        policy = cls(config, vlm_dir=vlm_dir_of(path), dataset_meta=dataset_meta if fine_tune else None)
        load_weights(policy, path / "model.safetensors", strict=strict, adapt=fine_tune and fine_tune.adapt)
        if config.runtime == "onnxruntime":
            policy.sample_actions = OnnxChunk(path, policy)  # refuses a missing or stale export
        policy.to(config.device)
        policy.eval()
        return policy
