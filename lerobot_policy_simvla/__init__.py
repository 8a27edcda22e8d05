"""SimVLA as a LeRobot policy plugin. Importing registers the `simvla` policy type and the env types; it
changes nothing of LeRobot's (compat.py)."""

from . import envs  # noqa: F401  registers the env types dataset_replay, libero_pro and simpler_widowx
from .configuration_simvla import SimVLAConfig
from .modeling_simvla import SimVLAPolicy
from .processor_simvla import make_simvla_pre_post_processors

__all__ = ["SimVLAConfig", "SimVLAPolicy", "make_simvla_pre_post_processors"]
