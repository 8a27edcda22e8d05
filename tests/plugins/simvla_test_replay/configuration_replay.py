from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig


@PreTrainedConfig.register_subclass("simvla_test_replay")
@dataclass
class ReplayConfig(PreTrainedConfig):
    """Replays the (n_steps, action_dim) buffer `actions` saved in the checkpoint, one row per step."""

    n_steps: int = 1  # rows of the stored sequence: the buffer shape must be known before loading
    task_log: str | None = None  # if set, append the `task` strings of every call as a JSON line
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: dict.fromkeys(("VISUAL", "STATE", "ACTION"), NormalizationMode.IDENTITY)
    )

    @property
    def observation_delta_indices(self):
        return None

    @property
    def action_delta_indices(self):
        return None

    @property
    def reward_delta_indices(self):
        return None

    def get_optimizer_preset(self):
        return AdamWConfig(lr=1e-4)

    def get_scheduler_preset(self):
        return None

    def validate_features(self):
        if "action" not in self.output_features:
            raise ValueError("ReplayConfig needs an 'action' output feature")
