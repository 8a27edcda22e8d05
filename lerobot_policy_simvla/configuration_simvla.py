"""SimVLA configuration. Every paper knob is a field with the paper's default.

Each field declares, once, what it accepts and where its default comes from (config_fields.py: a `knob` is a
paper knob with its source, a `setting` any other field with its reason). Sources: §x = paper section,
T6 = Table 6 (ablations, defaults row), T7 = Table 7 (simulation recipe), T8 = Table 8 (Galaxea recipe),
"authors" = the authors' public code where the paper is silent (docs/paper_to_code.md). FIX: deliberately
differs from the authors' code; the value that reproduces theirs is given.
"""

import logging
from dataclasses import dataclass

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from .checks import check_config, check_features
from .compat import VLM_SUBDIR, ConfigSavesVLMFolder, OldFieldNames, move_renamed_fields
from .config_fields import (
    A_FLAG,
    A_TEXT,
    Accepts,
    a_real,
    an_int,
    knob,
    one_of,
    optional_text,
    reals,
    setting,
)

HEAD_PRESETS = {"small": (768, 12, 12), "large": (1024, 24, 16)}  # (hidden, depth, heads), T6
EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"  # SmolVLA's and pi0's empty-camera names
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
__all__ = ["VLM_SUBDIR", "SimVLAConfig"]
logger = logging.getLogger(__name__)


KEY_LIST = Accepts(
    lambda v: v is None or (v and len(set(v)) == len(v) and all(isinstance(k, str) and k for k in v)),
    "None or a non-empty list of distinct camera keys",
)
LAYOUT = Accepts(
    lambda v: v is None or all(len(kd) == 2 and isinstance(kd[0], str) and an_int(1)(kd[1]) for kd in v),
    "None or [[key, dim ≥ 1], ...]",
)
NAMES = Accepts(lambda v: v is None or all(isinstance(n, str) for n in v), "None or a list of names")
MODES = Accepts(lambda v: isinstance(v, dict), "a {feature type: NormalizationMode} dict")
RTC = Accepts(lambda v: v is None or isinstance(v, RTCConfig), "None or an RTCConfig")
EVEN = Accepts(lambda v: an_int(2)(v) and v % 2 == 0, "an even int ≥ 2 (cos and sin halves)")
PROBABILITY = a_real(lo_open=False, hi=1.0, expected="a float in [0, 1)")
HEAD_OVERRIDE = an_int(1, "an int ≥ 1, or None for the head_size preset's", optional=True)
NORMALIZATION = {
    "VISUAL": NormalizationMode.IDENTITY,  # images use image_mean/std inside the policy
    "STATE": NormalizationMode.MEAN_STD,
    "ACTION": NormalizationMode.MEAN_STD,
}


@OptimizerConfig.register_subclass("simvla_adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """AdamW with torch's fused kernel (CUDA and CPU): the same update rule as one fused op over all of a
    group's tensors, instead of a Python loop of elementwise ops (with their temporaries) per parameter."""

    fused: bool = True  # AdamWConfig.build passes every field on to torch.optim.AdamW


@PreTrainedConfig.register_subclass("simvla")
@dataclass
class SimVLAConfig(ConfigSavesVLMFolder, PreTrainedConfig, OldFieldNames):
    # --- paper knobs: observation and action (one observation o_t: LeRobot's n_obs_steps = 1, §3.1) ------
    chunk_size: int = knob(10, an_int(1), "T6 default, T7 LIBERO: the action chunk horizon H")
    n_action_steps: int = knob(
        5, an_int(1, "an int ≥ 1 (and ≤ chunk_size)"), "§3.3, authors' LIBERO: executed before re-planning"
    )
    normalization_mapping: dict[str, NormalizationMode] = knob(
        NORMALIZATION, MODES, "T6: state and action normalization on (QUANTILES selectable; IDENTITY: off)"
    )
    normalization_eps: float = knob(
        1e-8, a_real(expected="a finite float > 0"), "LeRobot's, added to std (authors: 1e-6, as converted)"
    )
    # --- paper knobs: the VLM encoder E_φ (§3.1) -----------------------------------------------------------
    vlm_model_name: str = knob(
        "HuggingFaceTB/SmolVLM-500M-Instruct", Accepts(A_TEXT.test, "a hub id or a local directory"), "T6"
    )
    freeze_vlm: bool = knob(False, A_FLAG, "§3.1: the VLM is fine-tuned, not frozen")
    image_size: int = knob(
        384, an_int(1, "an int ≥ 1 (a multiple of the backbone's patch grid)"), "authors: 36 tokens per view"
    )
    image_mean: tuple[float, float, float] = knob(
        IMAGENET_MEAN, reals(3, -float("inf"), expected="3 finite floats"), "authors: ImageNet's, not 0.5"
    )
    image_std: tuple[float, float, float] = knob(
        IMAGENET_STD, reals(3, 0.0, lo_open=True, expected="3 finite floats > 0"), "authors: ImageNet's"
    )
    resize_interpolation: str = knob(
        "bilinear", one_of("bilinear", "bicubic"), "FIX: one mode (authors: bicubic train, bilinear serve)"
    )
    authors_resize_via: int | None = knob(
        None,
        an_int(1, "None or an int ≥ 1 (the intermediate size, e.g. 224)", optional=True),
        "FIX: one resize; simvla-convert sets the authors' 224 (their LIBERO serving, 256 → 224 → S)",
    )
    tokenizer_max_length: int = knob(50, an_int(1), "authors: instructions padded/truncated to 50 tokens")
    # held whatever the checkpoint's vlm/tokenizer_config.json says: the other side moves every text token
    tokenizer_padding_side: str = knob("right", one_of("right", "left"), "authors: right-padded to 50")
    mask_padding: bool = knob(True, A_FLAG, "FIX: text pads and padded context masked (authors: attended)")
    # --- paper knobs: the action head (§3.2) ---------------------------------------------------------------
    head_size: str = knob(
        "large", one_of(*HEAD_PRESETS), "§4.1, T6: large (1024, 24, 16); small (768, 12, 12)"
    )
    head_mlp_ratio: float = knob(4.0, a_real(), "authors")
    head_dropout: float = knob(0.1, a_real(lo_open=False, hi=1.0, expected="a float in [0, 1)"), "authors")
    head_time_dim: int = knob(32, EVEN, "authors: a 32-d sinusoid of the flow time")
    head_max_len: int = knob(512, an_int(2, "an int > chunk_size"), "authors: learned positions [1, 512, D]")
    conditioning: str = knob("concat", one_of("concat", "cross_attention", "adaln"), "T6, §3.2")
    # --- paper knobs: flow matching (§3.1) -----------------------------------------------------------------
    num_inference_steps: int = knob(10, an_int(1), "authors; §3.1: a small number of Euler steps")
    time_beta_alpha: float = knob(
        1.5, a_real(expected="a float > 0 (flow time t ~ Beta(alpha, 1))"), "authors (π0): t ~ Beta(1.5, 1)"
    )
    time_min: float = knob(0.001, a_real(lo_open=False, hi=1.0, expected="a float in [0, 1)"), "authors")
    action_target_offset: int = knob(
        0,
        an_int(0, "an int ≥ 0 (targets a[t + offset …]; negative would be the past)"),
        "FIX: targets a[t..t+H-1]; the authors use 1 (a[t+1..t+H])",
    )
    # --- paper knobs: the recipe (T6 defaults, T7) ----------------------------------------------------------
    optimizer_lr: float = knob(2e-4, a_real(), "T6, T7")
    vlm_lr_multiplier: float = knob(0.1, a_real(lo_open=False), "T6: 0.1 × lr (1.0 collapses LIBERO to 44 %)")
    optimizer_betas: tuple[float, float] = knob(
        (0.9, 0.95), reals(2, 0.0, hi=1.0, expected="two floats in [0, 1)"), "T7"
    )
    optimizer_eps: float = knob(1e-8, a_real(), "authors")
    optimizer_weight_decay: float = knob(0.0, a_real(lo_open=False), "T7")
    optimizer_grad_clip_norm: float = knob(1.0, a_real(), "authors")
    scheduler: str = knob("none", one_of("none", "cosine"), "T6: no scheduler (cosine selectable)")
    scheduler_warmup_steps: int = knob(0, an_int(0), "T6: no warm-up (1000 for Galaxea, T8)")
    scheduler_decay_steps: int = knob(150_000, an_int(1), "T7's training steps (the cosine ablation only)")
    scheduler_decay_lr: float = knob(0.0, a_real(lo_open=False), "the cosine ablation decays to 0")
    vlm_freeze_steps: int = knob(
        0, an_int(0), "T7: no warm-up (the authors' code can train only the action encoder/decoder first)"
    )
    dtype: str = knob(
        "auto",
        Accepts(
            one_of("auto", "bfloat16", "float32").test,
            "'auto' (bf16 where the device computes it natively), 'bfloat16' or 'float32'",
        ),
        "T7's bf16, where the device computes it natively, fp32 elsewhere (precision.py)",
    )

    # --- not paper knobs: which data the policy reads ------------------------------------------------------
    camera_keys: list[str] | None = setting(
        None, KEY_LIST, "the cameras the VLM sees, in order; None: every camera input feature, in input order"
    )
    empty_cameras: int = setting(
        0, an_int(0), "SmolVLA's and pi0's: up to N cameras may be missing; an empty view is masked out"
    )
    state_key: str = setting(
        "observation.state",
        Accepts(A_TEXT.test, "a feature key, e.g. 'observation.state'"),
        "the proprio s_t; a multi-key robot merges its keys first (simvla-merge-keys)",
    )
    action_layout: list[tuple[str, int]] | None = setting(
        None, LAYOUT, "a merged action's [[key, dim], ...] (simvla-merge-keys), read from the dataset"
    )
    action_feature_names: list[str] | None = setting(
        None, NAMES, "filled by LeRobot's make_policy: lerobot-rollout maps the action onto the robot's keys"
    )
    task_segment: int | None = setting(
        None,
        an_int(float("-inf"), "None or an int index into task.split('@')", optional=True),
        "Galaxea's '中文@English' tasks: keep segment [task_segment]; None: the whole text",
    )
    default_task: str | None = setting(
        None, optional_text("None or a non-empty instruction"), "for envs that give none (PushT); None: error"
    )
    language_dropout: float = setting(
        0.0,
        PROBABILITY,
        "in training, an instruction becomes the empty one (null conditioning) with this probability, as in "
        "SimVLA 2.0's Bridge recipe (configuration_simvla2.py)",
    )
    # --- not paper knobs: the head's size, weights, seeds -------------------------------------------------
    head_hidden_size: int | None = setting(None, HEAD_OVERRIDE, "overrides head_size's width; None: its")
    head_depth: int | None = setting(None, HEAD_OVERRIDE, "overrides head_size's depth; None: its")
    head_num_heads: int | None = setting(None, HEAD_OVERRIDE, "overrides head_size's heads; None: its")
    load_vlm_weights: bool = setting(
        True, A_FLAG, "False: the VLM's architecture, random init (tests, offline)"
    )
    noise_seed: int | None = setting(
        None, an_int(0, optional=True), "the same inference noise each episode; None: the global torch RNG"
    )
    train_seed: int | None = setting(
        None,
        an_int(0, optional=True),
        "training noise/dropout seeded per pass, so --resume is exact; None: the run's --seed, read when "
        "the policy is built (a fine-tune is a new run: its own --seed); an int: that seed, whatever --seed",
    )
    # --- not paper knobs: speed and memory (off: the plain path the paper's numbers come from) -------------
    prefix_cache: bool = setting(
        False,
        A_FLAG,
        "changes the model (the context never sees the actions): ~6x fewer head FLOPs, not §3.2",
    )
    inference_bf16: bool = setting(
        False, A_FLAG, "bf16 weights at inference where bf16 is native (precision.py); it then cannot train"
    )
    compile_model: bool = setting(
        False, A_FLAG, "torch.compile views → actions (rollout --use_torch_compile)"
    )
    cuda_graph: bool = setting(False, A_FLAG, "CUDA only: each Euler step replays the velocity's CUDA graph")
    runtime: str = setting(
        "torch",
        one_of("torch", "onnxruntime"),
        "onnxruntime: predict_action_chunk runs the checkpoint's ONNX graphs (simvla-export; onnx extra)",
    )
    gradient_checkpointing: bool = setting(False, A_FLAG, "recompute VLM and head activations: less memory")
    optimizer_fused: bool = setting(False, A_FLAG, "torch's fused AdamW kernel: the same update, faster")
    rtc_config: RTCConfig | None = setting(
        None, RTC, "Real-Time Chunking: lerobot-rollout --inference.type=rtc"
    )

    def __post_init__(self):
        super().__post_init__()
        try:
            move_renamed_fields(self)
            check_config(self)
        except ValueError as e:
            # lerobot-train's parser replaces this message with "Couldn't instantiate class SimVLAConfig"
            logger.error("invalid SimVLA config: %s", e)
            raise

    @property
    def head_dims(self) -> tuple[int, int, int]:
        """(hidden, depth, heads) of the head: head_size's preset, where no override is given."""
        preset = HEAD_PRESETS[self.head_size]
        overrides = (self.head_hidden_size, self.head_depth, self.head_num_heads)
        return tuple(p if o is None else o for p, o in zip(preset, overrides, strict=True))

    @property
    def tokenizer_source(self) -> str:
        """Where the instruction's tokenizer comes from: the VLM's own (SimVLA 2.0 names one apart)."""
        return self.vlm_model_name

    @property
    def lr_multipliers(self) -> dict[str, float]:
        """{parameter-name prefix: LR multiplier}: the optimizer groups (the policy's get_optim_params)."""
        return {"model.vlm.": self.vlm_lr_multiplier}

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
