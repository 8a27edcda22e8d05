"""The `simvla2` policy: SimVLA's policy and model, built from a SimVLA2Config (configuration_simvla2.py).

LeRobot finds a policy type's class by name, in the `modeling_` module beside its `configuration_` one:
this is that class. Everything it does is SimVLAPolicy's; the config picks the SigLIP backbone (vlm.py).
"""

from .configuration_simvla2 import SimVLA2Config
from .modeling_simvla import SimVLAPolicy


class SimVLA2Policy(SimVLAPolicy):
    config_class = SimVLA2Config
    name = "simvla2"
