# Imported for their side effect: importing registers the env types with lerobot.
from .dataset_replay import DatasetReplayEnvConfig
from .libero_pro import LiberoProEnvConfig
from .simpler_widowx import SimplerWidowXEnvConfig

__all__ = ["DatasetReplayEnvConfig", "LiberoProEnvConfig", "SimplerWidowXEnvConfig"]
