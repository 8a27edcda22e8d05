"""Fake robot `simvla_fake` of the tests and of `bench.py --rollout`: a 7-joint arm with a gripper and
cameras, no hardware.

Load it in lerobot-rollout with PYTHONPATH=benchmarks --robot.type=simvla_fake: the dist-info next to
this package makes LeRobot's register_third_party_plugins() import it. Every action it receives is
appended to `--robot.action_log` (JSON lines). With SIMVLA_FAKE_CHUNK_LOG=<file> in the environment,
every SimVLAPolicy.predict_action_chunk call is logged there too (see probe.py).
"""

import os

from .config_simvla_fake import SimVLAFakeRobotConfig
from .simvla_fake import SimVLAFakeRobot, policy_features

if os.environ.get("SIMVLA_FAKE_CHUNK_LOG"):
    from .probe import install_chunk_probe

    install_chunk_probe(os.environ["SIMVLA_FAKE_CHUNK_LOG"])

__all__ = ["SimVLAFakeRobot", "SimVLAFakeRobotConfig", "policy_features"]
