"""SimVLA as a LeRobot policy plugin. Importing registers the `simvla` policy type and the env types."""

import logging

from . import envs  # noqa: F401  registers the env types dataset_replay, libero_pro and simpler_widowx
from .configuration_simvla import SimVLAConfig
from .modeling_simvla import SimVLAPolicy
from .processor_simvla import make_simvla_pre_post_processors

__all__ = ["SimVLAConfig", "SimVLAPolicy", "make_simvla_pre_post_processors"]


class _TorchcodecFallbackInOneLine(logging.Filter):
    """LeRobot picks its video decoder whenever it builds a dataset config (every lerobot-train and -eval
    run): torchcodec, or pyav when torchcodec's FFmpeg libraries are missing, and then it logs torchcodec's
    whole load error, one traceback per FFmpeg version. The fallback works; say so in one line. (The
    LeRobot CLIs import plugins before they parse their config, so this is in place in time.)"""

    said = False

    def filter(self, record: logging.LogRecord) -> bool:
        if "'torchcodec' is installed but cannot be loaded" in str(record.msg):
            if self.said:  # once per process
                return False
            self.said = True
            record.msg = (
                "torchcodec cannot load here (no FFmpeg 4-8 libraries): LeRobot decodes videos with pyav "
                "instead, which works (install FFmpeg to use torchcodec)"
            )
            record.args = ()
        return True


logging.getLogger("lerobot.utils.import_utils").addFilter(_TorchcodecFallbackInOneLine())
