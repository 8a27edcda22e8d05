from .dataset_replay import DatasetReplayEnvConfig
from .libero_pro import LiberoProEnvConfig
