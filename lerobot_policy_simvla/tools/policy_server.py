"""`simvla-policy-server`: LeRobot's async policy server, able to serve SimVLA and SimVLA 2.0.

`python -m lerobot.async_inference.policy_server` never imports policy plugins and refuses any policy type
missing from its hard-coded SUPPORTED_POLICIES; this registers the plugins, admits "simvla" and "simvla2",
and runs LeRobot's own `serve` unchanged, with the same flags (--host, --port, --fps, --inference_latency,
...).
"""

import logging
import os

from lerobot.async_inference import policy_server
from lerobot.utils.import_utils import register_third_party_plugins

import lerobot_policy_simvla  # noqa: F401  registers the `simvla` and `simvla2` policy types

POLICY_TYPES = ("simvla", "simvla2")


def main() -> None:
    register_third_party_plugins()  # other lerobot_* plugins too, as the robot client does
    for policy_type in POLICY_TYPES:  # appended to the list object SendPolicyInstructions reads
        if policy_type not in policy_server.SUPPORTED_POLICIES:
            policy_server.SUPPORTED_POLICIES.append(policy_type)
    try:
        policy_server.serve()
    except KeyboardInterrupt:  # Ctrl-C: exit 0 at once. A normal interpreter teardown with gRPC's worker
        logging.shutdown()  # threads still alive can abort ("terminate called without an active exception")
        os._exit(0)


if __name__ == "__main__":
    main()
