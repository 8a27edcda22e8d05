"""Test-only policy `replay_echo`: replays a dataset's recorded actions, or zeros.

Load it in lerobot-eval with PYTHONPATH=tests/plugins
--policy.discover_packages_path=lerobot_policy_replay_echo.
"""

from .configuration_replay_echo import ReplayEchoConfig
from .modeling_replay_echo import ReplayEchoPolicy
from .processor_replay_echo import make_replay_echo_pre_post_processors

__all__ = ["ReplayEchoConfig", "ReplayEchoPolicy", "make_replay_echo_pre_post_processors"]
