"""SimVLA as a LeRobot policy plugin. Importing registers the `simvla` and `simvla2` (SimVLA 2.0) policy
types and the env types; it changes nothing of LeRobot's (compat.py)."""

from . import envs  # noqa: F401  registers the env types dataset_replay, libero_pro and simpler_widowx
from .configuration_simvla import SimVLAConfig
from .configuration_simvla2 import SimVLA2Config
from .modeling_simvla import SimVLAPolicy
from .modeling_simvla2 import SimVLA2Policy
from .processor_simvla import make_simvla_pre_post_processors
from .processor_simvla2 import make_simvla2_pre_post_processors

__all__ = [
    "SimVLA2Config",
    "SimVLA2Policy",
    "SimVLAConfig",
    "SimVLAPolicy",
    "make_simvla2_pre_post_processors",
    "make_simvla_pre_post_processors",
]
