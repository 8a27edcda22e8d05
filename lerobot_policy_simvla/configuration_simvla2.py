"""SimVLA 2.0 (`--policy.type=simvla2`): SimVLA with the VLM replaced by a vision-only SigLIP tower and a
randomly initialised instruction embedding over BERT's uncased vocabulary (no language pretraining).

The head, flow matching, policy wrapper, processors and checks are SimVLA's; what differs is this config's
defaults. Each cites the authors' file at `LUOyk1999/SimVLA2` revision 9ccca00 (docs/simvla2.md); the
defaults are their LIBERO recipe (training/train_libero.sh, evaluation/libero/*), and configs/simvla2_*.json
hold the other domains. Every field not listed here is SimVLA's, with the same value in their code
(models/transformer.py: the large head, dropout 0.1, xavier init, the 32-d time sinusoid; t ~ Beta(1.5, 1)).
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from .config_fields import A_FLAG, A_TEXT, Accepts, a_real, an_int, knob, redefault, setting
from .configuration_simvla import PROBABILITY, SimVLAConfig

SRC = "SimVLA2 "  # the authors' repository at 9ccca00


@PreTrainedConfig.register_subclass("simvla2")
@dataclass
class SimVLA2Config(SimVLAConfig):
    # --- observation and action -------------------------------------------------------------------------
    chunk_size: int = redefault(
        SimVLAConfig, "chunk_size", 10, SRC + "training/train_libero.sh: --num_actions 10"
    )
    n_action_steps: int = redefault(
        SimVLAConfig, "n_action_steps", 5, SRC + "evaluation/libero/libero_client.py: replan 5"
    )
    num_inference_steps: int = redefault(
        SimVLAConfig,
        "num_inference_steps",
        10,
        SRC + "evaluation/libero/serve_simvla2_libero.py: --flow_steps 10",
    )
    normalization_eps: float = redefault(
        SimVLAConfig, "normalization_eps", 1e-6, SRC + "models/action_hub.py: (x - mean) / (std + 1e-6)"
    )
    # --- the encoder: a vision tower and an instruction embedding ------------------------------------------
    vlm_model_name: str = knob(
        "google/siglip2-large-patch16-256",
        Accepts(A_TEXT.test, "a SigLIP hub id or local directory (a full SigLIP or its vision part)"),
        SRC + "models/configuration_simvla2.py: siglip_model_path (vision tower only, no pooling head)",
    )
    tokenizer_name: str = knob(
        "bert-base-uncased",
        Accepts(A_TEXT.test, "a tokenizer hub id or local directory"),
        SRC + "models/configuration_simvla2.py: tokenizer_name (its vocabulary only, no BERT weight)",
    )
    image_size: int = redefault(SimVLAConfig, "image_size", 256, SRC + "models/processing_simvla2.py")
    resize_interpolation: str = redefault(
        SimVLAConfig,
        "resize_interpolation",
        "bicubic",
        SRC + "models/processing_simvla2.py: bicubic, antialias",
    )
    mask_padding: bool = redefault(
        SimVLAConfig,
        "mask_padding",
        False,
        SRC + "models/processing_simvla2.py: TEXT_ATTN_MASK unset: pads attended",
    )
    num_views: int = knob(
        3, an_int(1), SRC + "models/processing_simvla2.py: num_views 3 view slots (only real views enter)"
    )
    language_dropout: float = knob(
        0.0,
        PROBABILITY,
        SRC + "datasets/dataset_base.py: lang_dropout_prob 0.0 (train_bridge.sh: 0.1, the empty instruction)",
    )
    # --- the action head --------------------------------------------------------------------------------
    head_max_len: int = redefault(
        SimVLAConfig, "head_max_len", 1024, SRC + "training/train_libero.sh: --max_len_seq 1024"
    )
    # --- the recipe ---------------------------------------------------------------------------------------
    optimizer_lr: float = redefault(
        SimVLAConfig, "optimizer_lr", 5e-4, SRC + "training/train_libero.sh: --learning_rate 5e-4"
    )
    vlm_lr_multiplier: float = redefault(
        SimVLAConfig, "vlm_lr_multiplier", 0.1, SRC + "training/train_libero.sh: --learning_coef_vision 0.1"
    )
    text_lr_multiplier: float = knob(
        1.0, a_real(lo_open=False), SRC + "training/train_libero.sh: --learning_coef_text 1.0"
    )
    scheduler_warmup_steps: int = redefault(
        SimVLAConfig,
        "scheduler_warmup_steps",
        2000,
        SRC + "training/train_libero.sh: --warmup_steps 2000 --use_warmup",
    )
    vlm_freeze_steps: int = redefault(
        SimVLAConfig,
        "vlm_freeze_steps",
        1000,
        SRC + "train_simvla2.py: --freeze_steps 1000 (theirs: LR 0; here: frozen)",
    )
    # --- not a knob --------------------------------------------------------------------------------------
    absolute_pose_actions: bool = setting(
        False,
        A_FLAG,
        "a converted Bridge or Fractal checkpoint: its actions are end-effector poses (their targets: Bridge "
        "absolute, Fractal xyz from the chunk's start), not an env's deltas; simpler_widowx refuses it",
    )

    @property
    def tokenizer_source(self) -> str:
        return self.tokenizer_name

    @property
    def lr_multipliers(self) -> dict[str, float]:
        """Their four groups: vision and text embedding at their multipliers; the head's core and its action
        encoder/decoder both at lr (the freeze window tells them apart)."""
        return {"model.vlm.text_embedding.": self.text_lr_multiplier, "model.vlm.": self.vlm_lr_multiplier}

    def validate_features(self) -> None:
        super().validate_features()
        if len(self.view_keys) > self.num_views:
            raise ValueError(
                f"{len(self.view_keys)} cameras {self.view_keys} do not fit num_views={self.num_views} view "
                "slots: choose cameras with --policy.camera_keys or raise --policy.num_views"
            )
