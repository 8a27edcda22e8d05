"""SimVLA configuration. Every paper knob is a field with the paper's default.

Citations: §x = paper section, T6 = Table 6 (ablations, defaults row), T7 = Table 7 (simulation recipe),
T8 = Table 8 (Galaxea recipe), "authors" = the authors' public code where the paper is silent
(docs/paper_to_code.md lists each such fact). Fields marked FIX deliberately differ from the authors'
code; the value that reproduces theirs is given.
"""

import contextlib
import contextvars
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from .checks import check_config, check_features, check_one_of

HEAD_PRESETS = {"small": (768, 12, 12), "large": (1024, 24, 16)}  # (hidden, depth, heads), T6
HEAD_FIELDS = ("head_hidden_size", "head_depth", "head_num_heads")  # what a preset fills in
EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"  # SmolVLA's and pi0's empty-camera names
VLM_SUBDIR = "vlm"  # VLM config + tokenizer inside every checkpoint: it rebuilds without the base VLM
logger = logging.getLogger(__name__)
_WARN_RENAMES = contextvars.ContextVar("simvla_warn_renames", default=True)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@contextlib.contextmanager
def renamed_fields_warn(warn: bool):
    """Whether configs built inside warn of their renamed fields (off for a file read a second time)."""
    token = _WARN_RENAMES.set(warn)
    try:
        yield
    finally:
        _WARN_RENAMES.reset(token)


@OptimizerConfig.register_subclass("simvla_adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """AdamW with torch's fused kernel (CUDA and CPU): the same update rule as one fused op over all of a
    group's tensors, instead of a Python loop of elementwise ops (with their temporaries) per parameter."""

    fused: bool = True  # AdamWConfig.build passes every field on to torch.optim.AdamW


@PreTrainedConfig.register_subclass("simvla")
@dataclass
class SimVLAConfig(PreTrainedConfig):
    # --- observation / action layout (one observation o_t: LeRobot's n_obs_steps = 1, §3.1) -----------
    chunk_size: int = 10  # action chunk horizon H (T6 default, T7 LIBERO)
    n_action_steps: int = 5  # executed before re-planning (authors: LIBERO receding horizon, §3.3)
    # Cameras in the order the VLM sees them; None = every VISUAL input feature in input order.
    camera_keys: list[str] | None = None
    # Cameras that may be missing (SmolVLA/pi0/X-VLA's field): adds N empty cameras
    # observation.images.empty_camera_{i}, and lets up to N cameras be missing from an observation. An
    # empty view keeps its slot and is masked out of the VLM and the head: it never changes the actions.
    empty_cameras: int = 0
    state_key: str = "observation.state"  # proprio s_t; multi-key robots: merge with simvla-merge-keys
    # [[key, dim], ...] of a merged action (simvla-merge-keys); read from the dataset when training on one.
    action_layout: list[tuple[str, int]] | None = None
    # The dataset's names of the action's dims, filled in by LeRobot's make_policy: lerobot-rollout (main)
    # maps the predicted vector onto the robot's action keys in this order.
    action_feature_names: list[str] | None = None
    # Galaxea-style "中文@English" tasks: keep segment [task_segment] of task.split("@"); None = whole text.
    task_segment: int | None = None
    default_task: str | None = None  # instruction for envs that give none (e.g. PushT); None: an error
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # images use image_mean/std inside the policy
            "STATE": NormalizationMode.MEAN_STD,  # T6: normalization on (QUANTILES selectable; IDENTITY: off)
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    normalization_eps: float = 1e-8  # added to std (LeRobot's); authors use 1e-6

    # --- VLM encoder E_φ (§3.1) --------------------------------------------------------------------
    vlm_model_name: str = "HuggingFaceTB/SmolVLM-500M-Instruct"  # hub id or local dir (T6 default backbone)
    load_vlm_weights: bool = True  # False: random init from the VLM's config (tests, offline)
    freeze_vlm: bool = False  # §3.1: the VLM is fine-tuned, not frozen, by default
    image_size: int = 384  # authors (36 tokens/view); must be a multiple of the backbone's patch grid
    image_mean: tuple[float, float, float] = IMAGENET_MEAN  # authors: ImageNet stats, not SigLIP's 0.5
    image_std: tuple[float, float, float] = IMAGENET_STD
    resize_interpolation: str = (
        "bilinear"  # FIX: one mode for train and eval (upstream: bicubic train, bilinear serve)
    )
    # The authors' LIBERO serving resizes twice, 256 → 224 (client) → image_size (server), PIL bilinear on
    # uint8 each time; simvla-convert sets 224 so a converted checkpoint sees their pixels. None: one resize.
    authors_resize_via: int | None = None
    tokenizer_max_length: int = 50  # authors: instructions padded/truncated to 50 tokens
    mask_padding: bool = (
        True  # FIX: mask text pads in the VLM and padded context in the head (upstream: False)
    )

    # --- action head (§3.2) --------------------------------------------------------------------------
    head_size: str = "large"  # §4.1 "small vs. large"; T6 default: large (1024, 24, 16); small (768, 12, 12)
    # The head's width / depth / attention heads: None = the preset's value (filled in at construction).
    head_hidden_size: int | None = None
    head_depth: int | None = None
    head_num_heads: int | None = None
    head_mlp_ratio: float = 4.0  # authors
    head_dropout: float = 0.1  # authors (attention and MLP)
    head_time_dim: int = 32  # authors: 32-d sinusoid
    head_max_len: int = 512  # authors: learned position embedding [1, 512, hidden]
    conditioning: str = "concat"  # T6: concat (default) | cross_attention | adaln
    # The prefix cache: context tokens do not attend to action tokens, so their per-layer keys and values are
    # computed once per chunk (~6x fewer head FLOPs). Changes the model: not the paper's (§3.2), so off.
    prefix_cache: bool = False

    # --- flow matching (§3.1) ------------------------------------------------------------------------
    num_inference_steps: int = 10  # Euler steps (authors; §3.1 "a small number")
    time_beta_alpha: float = 1.5  # t ~ Beta(1.5, 1)·0.999 + 0.001 (authors, the π0 sampler)
    time_min: float = 0.001
    noise_seed: int | None = None  # seed the inference noise per episode; None = global torch RNG
    action_target_offset: int = 0  # FIX: targets a[t..t+H-1]; upstream uses 1 (a[t+1..t+H])

    # --- recipe (T6 defaults, T7) ----------------------------------------------------------------------
    optimizer_lr: float = 2e-4  # T6/T7
    vlm_lr_multiplier: float = 0.1  # T6: the VLM trains at 0.1 × lr (1.0 collapses LIBERO to 44 %)
    optimizer_betas: tuple[float, float] = (0.9, 0.95)  # T7
    optimizer_eps: float = 1e-8  # authors
    optimizer_weight_decay: float = 0.0  # T7
    optimizer_grad_clip_norm: float = 1.0  # authors
    scheduler: str = "none"  # T6: none (cosine selectable)
    scheduler_warmup_steps: int = 0  # T6: 0 (1000 for Galaxea, T8)
    scheduler_decay_steps: int = 150_000  # cosine only: T7 training steps
    scheduler_decay_lr: float = 0.0  # cosine only: final lr
    vlm_freeze_steps: int = 0  # authors train only the action encoder/decoder for their first 1000 steps
    train_seed: int | None = 0  # training noise/dropout seeded per step, so --resume continues exactly
    # T7: bf16 mixed precision in training (autocast in the policy's forward). "auto": bf16 where the device
    # computes it natively, fp32 elsewhere (precision.py; it reads the hardware, unlike EO1's "auto").
    dtype: str = "auto"

    # --- speed / memory (same math) ------------------------------------------------------------------
    # bf16 inference where the device computes bf16 natively (elsewhere the weights stay fp32, logged): the
    # weights are cast once, when the policy is built or loaded; it then neither trains nor saves (the fp32
    # weights are gone). Matmul inputs (noise, state, time embedding) run under autocast.
    inference_bf16: bool = False
    compile_model: bool = False  # torch.compile views → actions in one graph (rollout --use_torch_compile)
    cuda_graph: bool = False  # CUDA only: each Euler step replays the head's velocity from a CUDA graph
    gradient_checkpointing: bool = False  # recompute VLM and head activations in backward: less memory
    optimizer_fused: bool = False  # torch's fused AdamW kernel: same update, ~3x faster optimizer step

    # --- deployment ----------------------------------------------------------------------------------
    rtc_config: RTCConfig | None = None  # Real-Time Chunking; set by lerobot-rollout --inference.type=rtc

    # --- renamed fields: LeRobot parses every config.json with draccus, before any plugin code runs, and
    # draccus refuses unknown fields, so an old name stays a field for the checkpoints that hold it; its value
    # moves to the new field when the config is built ---------------------------------------------------
    context_attends_actions: bool | None = None  # now prefix_cache (= not context_attends_actions)

    # (VLM config, tokenizer) of the policy built from this config, set by SimVLAPolicy; not a field. Saved as
    # vlm/ beside config.json by every save of the config (LeRobot main's DCP-only and PEFT checkpoints too).
    vlm_config_and_tokenizer = None

    def _save_pretrained(self, save_directory) -> None:
        super()._save_pretrained(save_directory)
        if self.vlm_config_and_tokenizer is not None:
            vlm_config, tokenizer = self.vlm_config_and_tokenizer
            vlm_dir = Path(save_directory) / VLM_SUBDIR
            vlm_config.save_pretrained(vlm_dir)
            tokenizer.save_pretrained(vlm_dir, legacy_format=False)

    def __post_init__(self):
        super().__post_init__()
        try:
            self._move_renamed_fields()
            self._fill_head_from_preset()
            check_config(self)
        except ValueError as e:
            # lerobot-train's parser replaces this message with "Couldn't instantiate class SimVLAConfig"
            logger.error("invalid SimVLA config: %s", e)
            raise

    def _move_renamed_fields(self) -> None:
        if self.context_attends_actions is None:
            return
        prefix_cache = not self.context_attends_actions
        if self.prefix_cache and not prefix_cache:
            raise ValueError(
                "context_attends_actions=True (its old name: a config saved before the rename) and "
                "prefix_cache=True disagree: keep only prefix_cache"
            )
        if _WARN_RENAMES.get():
            logger.warning(
                "context_attends_actions is now prefix_cache: read context_attends_actions=%s as "
                "prefix_cache=%s (saving the checkpoint again writes the new name)",
                self.context_attends_actions,
                prefix_cache,
            )
        self.prefix_cache, self.context_attends_actions = prefix_cache, None

    def _fill_head_from_preset(self) -> None:
        check_one_of("head_size", self.head_size, list(HEAD_PRESETS))
        for name, value in zip(HEAD_FIELDS, HEAD_PRESETS[self.head_size], strict=True):
            if getattr(self, name) is None:
                setattr(self, name, value)

    @property
    def rtc_enabled(self) -> bool:
        return self.rtc_config is not None and self.rtc_config.enabled

    # --- features ------------------------------------------------------------------------------------
    # Camera sets: LeRobot's `image_features` (every camera input feature), `cameras` (those the policy
    # reads, in VLM order), `empty_camera_keys` (the empty cameras), `view_keys` (the VLM's view slots:
    # the cameras, then the empty cameras; a batch's images, one per slot, are its views).
    @property
    def empty_camera_keys(self) -> list[str]:
        return [f"{EMPTY_CAMERA_PREFIX}{i}" for i in range(self.empty_cameras)]

    @property
    def cameras(self) -> list[str]:
        """The cameras an observation provides, in the order the VLM sees them."""
        if self.camera_keys is not None:
            return list(self.camera_keys)
        return [k for k in self.image_features if k not in self.empty_camera_keys]

    @property
    def view_keys(self) -> list[str]:
        """Every view slot of the VLM: the cameras, then the empty cameras."""
        return self.cameras + self.empty_camera_keys

    def validate_features(self) -> None:
        """Called by the policy: the empty cameras become input features (as SmolVLA's, never
        in a batch), then the features are checked (checks.check_features)."""
        visual = [k for k in self.image_features if k not in self.empty_camera_keys]
        for key in self.empty_camera_keys:
            shape = self.input_features[visual[0]].shape if visual else (3, self.image_size, self.image_size)
            self.input_features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
        check_features(self)

    @property
    def state_dim(self) -> int:
        return self.input_features[self.state_key].shape[0]

    @property
    def action_dim(self) -> int:
        return self.output_features["action"].shape[0]

    # --- LeRobot hooks -------------------------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.action_target_offset, self.action_target_offset + self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        adamw = FusedAdamWConfig if self.optimizer_fused else AdamWConfig
        return adamw(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self):
        if self.scheduler == "cosine":
            return CosineDecayWithWarmupSchedulerConfig(
                num_warmup_steps=self.scheduler_warmup_steps,
                num_decay_steps=self.scheduler_decay_steps,
                peak_lr=self.optimizer_lr,
                decay_lr=self.scheduler_decay_lr,
            )
        if self.scheduler_warmup_steps > 0:
            return ConstantWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)
        return None
