"""`simvla-policy-server` end to end: the real console script, driven over gRPC with LeRobot's own stubs and
message types, exactly as `lerobot.async_inference.robot_client` sends them."""

import os
import pickle
import signal
import socket
import subprocess
import time

import grpc
import numpy as np
import pytest
import torch
from conftest import BIN, tiny_policy_of
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_policy_simvla import make_simvla_pre_post_processors

ACTION_MEAN, ACTION_STD = 100.0, 0.01  # unnormalised actions land near 100: the server ran the postprocessor
STATS = {
    "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
    "action": {"mean": torch.full((7,), ACTION_MEAN), "std": torch.full((7,), ACTION_STD)},
}
JOINTS = [f"s{i}" for i in range(8)]  # the checkpoint's 8-d state, as a robot's named joint values
CAMERA = (48, 64, 3)  # the robot's resolution; the server resizes to the checkpoint's 32×32


@pytest.fixture(scope="module", params=["simvla", "simvla2"])
def checkpoint(request, tmp_path_factory):
    """(policy type, checkpoint dir) of a tiny policy of each type the server admits."""
    path = tmp_path_factory.mktemp("server_ckpt") / "pretrained_model"
    policy = tiny_policy_of(request.param, request).eval()
    policy.save_pretrained(path)
    for pipeline in make_simvla_pre_post_processors(policy.config, STATS):
        pipeline.save_pretrained(path)
    return request.param, path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, log, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"server exited with {proc.returncode}:\n{log.read_text()[-4000:]}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"server did not listen on {port} within {timeout} s:\n{log.read_text()[-4000:]}")


def robot_observation(timestep: int, rng) -> TimedObservation:
    raw = {name: float(v) for name, v in zip(JOINTS, rng.normal(size=8), strict=True)}
    raw |= {cam: rng.integers(0, 256, CAMERA, dtype=np.uint8) for cam in ("image", "image2")}
    raw["task"] = "pick up the black bowl"
    return TimedObservation(timestamp=time.time(), timestep=timestep, observation=raw, must_go=True)


def send_observation(stub, obs: TimedObservation) -> None:
    stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation), timeout=30)


def policy_setup(policy_type: str, path, actions_per_chunk: int) -> services_pb2.PolicySetup:
    robot_features = dict.fromkeys(JOINTS, float) | {"image": CAMERA, "image2": CAMERA}
    features = hw_to_dataset_features(robot_features, "observation", use_video=False)
    config = RemotePolicyConfig(policy_type, str(path), features, actions_per_chunk, "cpu")
    return services_pb2.PolicySetup(data=pickle.dumps(config))


@pytest.mark.timeout(300)
def test_policy_server_serves_simvla_chunks(checkpoint, tmp_path):
    policy_type, checkpoint = checkpoint
    port, log = free_port(), tmp_path / "server.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [str(BIN / "simvla-policy-server"), "--host=127.0.0.1", f"--port={port}"],
            cwd=tmp_path,  # LeRobot's server writes logs/ into its working directory
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            # a Ctrl-C must reach it even when pytest runs with SIGINT ignored (a background job)
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        wait_for_port(port, proc, log)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty(), timeout=30)

        # LeRobot's own refusal is untouched, and its list of supported policies now names both types
        with pytest.raises(grpc.RpcError) as refused:
            stub.SendPolicyInstructions(policy_setup("no_such_policy", checkpoint, 5), timeout=30)
        assert "Policy type no_such_policy not supported" in refused.value.details()
        assert "'simvla'" in refused.value.details() and "'simvla2'" in refused.value.details()

        stub.SendPolicyInstructions(policy_setup(policy_type, checkpoint, 5), timeout=120)
        send_observation(stub, robot_observation(timestep=3, rng=np.random.default_rng(0)))
        reply = stub.GetActions(services_pb2.Empty(), timeout=60)
        assert reply.data, f"the server returned no actions:\n{log.read_text()[-4000:]}"
        chunk = pickle.loads(reply.data)  # list[TimedAction], as robot_client unpickles it

        assert [a.get_timestep() for a in chunk] == [3, 4, 5, 6, 7]  # actions_per_chunk of the 10
        for timed in chunk:
            action = timed.get_action()
            assert action.shape == (7,) and action.dtype == torch.float32
            assert torch.isfinite(action).all()
            assert (action - ACTION_MEAN).abs().max() < 5, action  # unnormalised by the saved stats
        assert chunk[1].get_timestamp() - chunk[0].get_timestamp() == pytest.approx(1 / 30)

        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0, log.read_text()[-4000:]
    finally:
        channel.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
