"""Test-only LeRobot policy plugin: open-loop replay of a recorded action sequence.

A positive control for the offline LIBERO pipeline (a replayed scripted demo must succeed in
`lerobot-eval`) and a probe that logs the `task` strings the policy receives. Load it with
`PYTHONPATH=tests/plugins lerobot-eval --policy.discover_packages_path=simvla_test_replay ...`.
"""

from .configuration_replay import ReplayConfig  # registers the policy type "simvla_test_replay"

__all__ = ["ReplayConfig"]
