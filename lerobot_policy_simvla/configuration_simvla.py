"""SimVLA configuration. Every paper knob is a field with the paper's default.

Citations: §x = paper section, T6 = Table 6 (ablations, defaults row), T7 = Table 7 (simulation recipe),
T8 = Table 8 (Galaxea recipe), "authors" = the authors' public code where the paper is silent
(docs/paper_to_code.md lists each such fact). Fields marked FIX deliberately differ from the authors'
code; the value that reproduces theirs is given.
"""

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

CONDITIONING_MODES = ("concat", "cross_attention", "adaln")  # T6 "Condition injection"
HEAD_PRESETS = {"small": (768, 12, 12), "large": (1024, 24, 16)}  # (hidden, depth, heads), T6
HEAD_FIELDS = ("head_hidden_size", "head_depth", "head_num_heads")  # what a preset fills in
EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"  # SmolVLA's and pi0's placeholder names
VLM_SUBDIR = "vlm"  # VLM config + tokenizer inside every checkpoint: it rebuilds without the base VLM
logger = logging.getLogger(__name__)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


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
    # Views that may be absent (SmolVLA/pi0/X-VLA's field): adds N always-blank placeholder cameras
    # observation.images.empty_camera_{i}, and lets up to N cameras be missing from an observation. A
    # blank view keeps its slot and is masked out of the VLM and the head: it never changes the actions.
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
    head_size: str = "large"  # preset, T6 default: large (1024, 24, 16); "small" = (768, 12, 12)
    # The head's width / depth / attention heads: None = the preset's value (filled in at construction).
    head_hidden_size: int | None = None
    head_depth: int | None = None
    head_num_heads: int | None = None
    head_mlp_ratio: float = 4.0  # authors
    head_dropout: float = 0.1  # authors (attention and MLP)
    head_time_dim: int = 32  # authors: 32-d sinusoid
    head_max_len: int = 512  # authors: learned position embedding [1, 512, hidden]
    conditioning: str = "concat"  # T6: concat (default) | cross_attention | adaln
    # False = the "prefix cache": context tokens do not attend to action tokens, so their per-layer keys and
    # values are computed once per chunk (~6x fewer head FLOPs). Changes the model: not the paper's.
    context_attends_actions: bool = True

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
    dtype: str = "bfloat16"  # T7: bf16 mixed precision in training (autocast in the policy's forward)

    # --- speed / memory (same math) ------------------------------------------------------------------
    # bf16 inference: the weights are cast once, when the policy is built or loaded; it then neither trains
    # nor saves (the fp32 weights are gone). Matmul inputs (noise, state, time embedding) run under autocast.
    inference_bf16: bool = False
    compile_model: bool = False  # torch.compile views → actions in one graph (rollout --use_torch_compile)
    cuda_graph: bool = False  # CUDA only: each Euler step replays the head's velocity from a CUDA graph
    gradient_checkpointing: bool = False  # recompute VLM and head activations in backward: less memory
    optimizer_fused: bool = False  # torch's fused AdamW kernel: same update, ~3x faster optimizer step

    # --- deployment ----------------------------------------------------------------------------------
    rtc_config: RTCConfig | None = None  # Real-Time Chunking; set by lerobot-rollout --inference.type=rtc

    # (VLM config, tokenizer) of the policy built from this config, set by SimVLAPolicy; not a field. Saved as
    # vlm/ beside config.json by every save of the config (LeRobot main's DCP-only and PEFT checkpoints too).
    vlm_files = None

    def _save_pretrained(self, save_directory) -> None:
        super()._save_pretrained(save_directory)
        if self.vlm_files is not None:
            vlm_config, tokenizer = self.vlm_files
            vlm_dir = Path(save_directory) / VLM_SUBDIR
            vlm_config.save_pretrained(vlm_dir)
            tokenizer.save_pretrained(vlm_dir, legacy_format=False)

    def __post_init__(self):
        super().__post_init__()
        try:
            self._fill_head_from_preset()
            self._validate()
        except ValueError as e:
            # lerobot-train's parser replaces this message with "Couldn't instantiate class SimVLAConfig"
            logger.error("invalid SimVLA config: %s", e)
            raise

    def _fill_head_from_preset(self) -> None:
        if self.head_size not in HEAD_PRESETS:
            raise ValueError(f"head_size={self.head_size!r} is invalid: expected one of {list(HEAD_PRESETS)}")
        for name, value in zip(HEAD_FIELDS, HEAD_PRESETS[self.head_size], strict=True):
            if getattr(self, name) is None:
                setattr(self, name, value)

    def _validate(self) -> None:
        """Every field at construction: the message names the field, the bad value and what is accepted."""
        for name, (accepts, expected) in FIELD_RULES.items():
            value = getattr(self, name)
            try:
                ok = bool(accepts(value))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"{name}={value!r} is invalid: expected {expected}")
        if self.n_obs_steps != 1:
            raise ValueError(
                f"n_obs_steps={self.n_obs_steps} is invalid: SimVLA conditions on one observation "
                "o_t (§3.1), so it must be 1"
            )
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps={self.n_action_steps} is invalid: at most chunk_size={self.chunk_size}"
            )
        if self.head_hidden_size % self.head_num_heads:
            raise ValueError(
                f"head_hidden_size={self.head_hidden_size} is invalid: not divisible by head_num_heads="
                f"{self.head_num_heads}; set --policy.head_hidden_size / --policy.head_num_heads so it is"
            )
        if self.head_max_len <= self.chunk_size:
            raise ValueError(
                f"head_max_len={self.head_max_len} is invalid: the head's sequence holds chunk_size="
                f"{self.chunk_size} action tokens plus the VLM tokens, so it must exceed chunk_size"
            )
        if not self.context_attends_actions and self.conditioning != "concat":
            raise ValueError(
                "context_attends_actions=False is invalid here: it only applies to conditioning='concat'"
            )
        missing = sorted({"VISUAL", "STATE", "ACTION"} - set(self.normalization_mapping))
        if missing:
            raise ValueError(
                f"normalization_mapping={self.normalization_mapping} is invalid: it lacks {missing} "
                "(give every feature type a mode; IDENTITY turns normalization off on purpose)"
            )
        if self.cuda_graph and self.compile_model:
            raise ValueError(
                "cuda_graph and compile_model are alternatives: pick one (torch.compile with "
                "mode='reduce-overhead' would capture CUDA graphs itself)"
            )
        self.check_rtc()

    @property
    def rtc_enabled(self) -> bool:
        return self.rtc_config is not None and self.rtc_config.enabled

    def check_rtc(self) -> None:
        """Also called when lerobot-rollout sets rtc_config on a loaded policy."""
        rtc = self.rtc_config
        if self.rtc_enabled and rtc.execution_horizon > self.chunk_size:
            raise ValueError(
                f"RTC execution_horizon={rtc.execution_horizon} exceeds chunk_size={self.chunk_size}: the "
                "previous chunk's leftover is cut to the horizon and must fit in one chunk; set "
                f"--inference.rtc.execution_horizon={self.chunk_size} or less"
            )
        if self.cuda_graph and self.rtc_enabled:
            raise ValueError(
                "cuda_graph=True cannot run with Real-Time Chunking (the graphed Euler step has no RTC "
                "guidance, and it is unverified without a GPU): leave --policy.cuda_graph off, or use "
                "--inference.type=sync"
            )

    # --- features ------------------------------------------------------------------------------------
    # Camera sets: LeRobot's `image_features` (every camera input feature), `cameras` (those the policy
    # reads, in VLM order), `empty_camera_keys` (always-blank placeholders), `views` (the VLM's view slots).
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
    def views(self) -> list[str]:
        """Every view slot of the VLM: the cameras, then the empty-camera placeholders."""
        return self.cameras + self.empty_camera_keys

    def validate_features(self) -> None:
        """Called by the policy: fail early, naming what is missing and how to fix it."""
        visual = [k for k in self.image_features if k not in self.empty_camera_keys]
        if not visual:
            raise ValueError(
                "SimVLA needs at least one camera (a VISUAL input feature); the dataset/env has none"
            )
        for key in self.empty_camera_keys:  # as SmolVLA: placeholders are input features, never in a batch
            self.input_features[key] = PolicyFeature(
                type=FeatureType.VISUAL, shape=self.input_features[visual[0]].shape
            )
        for cam in self.cameras:
            if cam not in visual:
                raise ValueError(
                    f"camera_keys lists {cam!r}, which is not a camera input feature; available: "
                    f"{visual}. Fix --policy.camera_keys or map names with --rename_map"
                )
        if self.state_key not in self.input_features:
            states = [k for k, ft in self.input_features.items() if ft.type is FeatureType.STATE]
            raise ValueError(
                f"state feature {self.state_key!r} not found in input features (state features: {states}). "
                "For datasets with several state/action keys (e.g. Galaxea) first run `simvla-merge-keys`, "
                "or set --policy.state_key"
            )
        if "action" not in self.output_features:
            raise ValueError(
                f"SimVLA predicts the feature 'action'; output features are {list(self.output_features)}."
                " Merge per-key actions with `simvla-merge-keys`"
            )
        if self.action_layout is not None and sum(d for _, d in self.action_layout) != self.action_dim:
            raise ValueError(
                f"action_layout {self.action_layout} does not add up to the action dim {self.action_dim}"
            )
        for key in [self.state_key, "action"]:
            ft = {**self.input_features, **self.output_features}[key]
            if len(ft.shape) != 1:
                raise ValueError(f"{key} must be a 1-D vector, got shape {ft.shape}")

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


# --- field rules (used by SimVLAConfig._validate) ---------------------------------------------------
def _int(lo: int):
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and lo <= v


def _real(lo: float, hi: float = math.inf, lo_open: bool = False):
    """A finite real number ≥ lo (> lo if lo_open) and < hi: every bounded field is [lo, hi) or (lo, hi)."""

    def accepts(v):
        return (
            isinstance(v, int | float)
            and not isinstance(v, bool)
            and math.isfinite(v)
            and (lo < v if lo_open else lo <= v)
            and v < hi
        )

    return accepts


def _optional(rule):
    return lambda v: v is None or rule(v)


def _one_of(*values):
    return lambda v: v in values


def _each(n: int, rule):
    return lambda v: len(v) == n and all(rule(x) for x in v)


# Field → (accepts the value?, what is accepted). Checked at construction (_validate), so a bad flag fails
# before any model is built.
FIELD_RULES = {
    "chunk_size": (_int(1), "an int ≥ 1"),
    "n_action_steps": (_int(1), "an int ≥ 1 (and ≤ chunk_size)"),
    "camera_keys": (
        _optional(
            lambda v: len(v) >= 1 and len(set(v)) == len(v) and all(isinstance(k, str) and k for k in v)
        ),
        "None or a non-empty list of distinct camera keys",
    ),
    "empty_cameras": (_int(0), "an int ≥ 0"),
    "state_key": (lambda v: isinstance(v, str) and v, "a feature key, e.g. 'observation.state'"),
    "action_layout": (
        _optional(lambda v: all(isinstance(k, str) and _int(1)(d) for k, d in v)),
        "None or [[key, dim ≥ 1], ...]",
    ),
    "task_segment": (_optional(_int(-math.inf)), "None or an int index into task.split('@')"),
    "default_task": (
        _optional(lambda v: isinstance(v, str) and v.strip()),
        "None or a non-empty instruction",
    ),
    "normalization_eps": (_real(0.0, lo_open=True), "a finite float > 0"),
    "vlm_model_name": (lambda v: isinstance(v, str) and v, "a hub id or a local directory"),
    "image_size": (_int(1), "an int ≥ 1 (a multiple of the backbone's patch grid)"),
    "image_mean": (_each(3, _real(-math.inf)), "3 finite floats"),
    "image_std": (_each(3, _real(0.0, lo_open=True)), "3 finite floats > 0"),
    "resize_interpolation": (_one_of("bilinear", "bicubic"), "'bilinear' or 'bicubic'"),
    "authors_resize_via": (_optional(_int(1)), "None or an int ≥ 1 (the intermediate size, e.g. 224)"),
    "tokenizer_max_length": (_int(1), "an int ≥ 1"),
    "head_hidden_size": (_int(1), "an int ≥ 1, or None for the preset's"),
    "head_depth": (_int(1), "an int ≥ 1, or None for the preset's"),
    "head_num_heads": (_int(1), "an int ≥ 1, or None for the preset's"),
    "head_mlp_ratio": (_real(0.0, lo_open=True), "a float > 0"),
    "head_dropout": (_real(0.0, 1.0), "a float in [0, 1)"),
    "head_time_dim": (lambda v: _int(2)(v) and v % 2 == 0, "an even int ≥ 2 (cos and sin halves)"),
    "head_max_len": (_int(2), "an int > chunk_size"),
    "conditioning": (_one_of(*CONDITIONING_MODES), f"one of {CONDITIONING_MODES}"),
    "num_inference_steps": (_int(1), "an int ≥ 1"),
    "time_beta_alpha": (_real(0.0, lo_open=True), "a float > 0 (flow time t ~ Beta(alpha, 1))"),
    "time_min": (_real(0.0, 1.0), "a float in [0, 1)"),
    "noise_seed": (_optional(_int(0)), "None or an int ≥ 0"),
    "action_target_offset": (_int(0), "an int ≥ 0 (targets a[t + offset …]; negative would be the past)"),
    "optimizer_lr": (_real(0.0, lo_open=True), "a float > 0"),
    "vlm_lr_multiplier": (_real(0.0), "a float ≥ 0"),
    "optimizer_betas": (
        lambda v: len(v) == 2 and all(_real(0.0, 1.0)(b) for b in v),
        "two floats in [0, 1)",
    ),
    "optimizer_eps": (_real(0.0, lo_open=True), "a float > 0"),
    "optimizer_weight_decay": (_real(0.0), "a float ≥ 0"),
    "optimizer_grad_clip_norm": (_real(0.0, lo_open=True), "a float > 0"),
    "scheduler": (_one_of("none", "cosine"), "'none' or 'cosine'"),
    "scheduler_warmup_steps": (_int(0), "an int ≥ 0"),
    "scheduler_decay_steps": (_int(1), "an int ≥ 1"),
    "scheduler_decay_lr": (_real(0.0), "a float ≥ 0"),
    "vlm_freeze_steps": (_int(0), "an int ≥ 0"),
    "train_seed": (_optional(_int(0)), "None or an int ≥ 0"),
    "dtype": (_one_of("bfloat16", "float16", "float32"), "'bfloat16', 'float16' or 'float32'"),
    "rtc_config": (lambda v: v is None or isinstance(v, RTCConfig), "None or an RTCConfig"),
}
