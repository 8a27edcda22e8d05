from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.optim import AdamWConfig


@PreTrainedConfig.register_subclass("replay_echo")
@dataclass
class ReplayEchoConfig(PreTrainedConfig):
    """`recorded`: look the served `observation.state` up in the dataset at `dataset_root` and return
    that frame's recorded action (errors if the state is not in the dataset, i.e. the env served a
    wrong frame). `zeros`: return zeros."""

    mode: str = "recorded"
    dataset_root: str = ""

    def __post_init__(self):
        super().__post_init__()
        if self.mode not in ("recorded", "zeros"):
            raise ValueError(f"mode must be 'recorded' or 'zeros', got {self.mode!r}")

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
        pass
