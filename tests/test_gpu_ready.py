"""GPU-ready by construction, checked on the CPU: after an episode's first chunk, the predict path builds no
tensor from host data (on CUDA each would be a blocking copy from pageable memory), and a training step reads
the device once. Counted with spies, as test_fast_paths.py counts the predict path's syncs."""

import sys
from collections import Counter
from pathlib import Path

import pytest
import torch
from conftest import make_batch, make_config
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from test_fast_paths import PACKAGE, count_plugin_syncs

from lerobot_policy_simvla import SimVLAPolicy

FROM_HOST = ("tensor", "as_tensor", "asarray", "from_numpy")  # torch functions that take host data


def count_host_tensors(monkeypatch) -> Counter:
    """Patch torch's constructors from host data; count each call by the file of its nearest caller outside
    torch ("plugin" for this package's code, else the file)."""
    sites: Counter = Counter()
    torch_dir = str(Path(torch.__file__).parent)

    def counted(original):
        def make(*args, **kwargs):
            frame = sys._getframe(1)
            while frame is not None and frame.f_code.co_filename.startswith(torch_dir):
                frame = frame.f_back
            where = frame.f_code.co_filename if frame is not None else "?"
            sites["plugin" if where.startswith(PACKAGE) else Path(where).name] += 1
            return original(*args, **kwargs)

        return make

    for name in FROM_HOST:
        monkeypatch.setattr(torch, name, counted(getattr(torch, name)))
    return sites


def second_chunk(policy: SimVLAPolicy, batch: dict, monkeypatch) -> tuple[Counter, list[str]]:
    for _ in range(policy.config.n_action_steps):  # the first chunk: caches fill, the noise generator starts
        policy.select_action(batch)
    made, syncs = count_host_tensors(monkeypatch), count_plugin_syncs(monkeypatch)
    for _ in range(policy.config.n_action_steps):  # the second chunk, and the queue it fills
        policy.select_action(batch)
    return made, syncs


@pytest.mark.parametrize("missing_camera", [False, True], ids=["two_cameras", "an_empty_view"])
def test_the_second_chunk_copies_nothing_from_the_host(tiny_smolvlm, monkeypatch, missing_camera):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, empty_cameras=int(missing_camera))).eval()
    batch = make_batch(batch_size=1)
    if missing_camera:
        del batch["observation.images.image2"]  # its slot is empty: the view mask is made on the device
    made, syncs = second_chunk(policy, batch, monkeypatch)
    assert made["plugin"] == 0 and sum(made.values()) <= 1, made
    assert len(syncs) == 1 and "checks.py" in syncs[0], syncs


def test_with_rtc_lerobots_loop_makes_one_time_tensor_per_euler_step(tiny_smolvlm, monkeypatch):
    """RTC runs LeRobot's euler_integrate (its guidance is LeRobot's): the plugin still makes none."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    policy.config.rtc_config = RTCConfig(execution_horizon=5)
    policy.init_rtc_processor()
    batch = make_batch(batch_size=1)
    leftover = policy.predict_action_chunk(batch)[0, 5:]
    made = count_host_tensors(monkeypatch)
    policy.predict_action_chunk(batch, inference_delay=2, prev_chunk_left_over=leftover)
    assert made["plugin"] == 0 and made["flow_matching.py"] == policy.config.num_inference_steps, made


@pytest.mark.parametrize("bf16", [False, True], ids=["fp32", "bf16"])
@pytest.mark.usefixtures("bf16_native")
def test_the_own_euler_loop_gives_lerobots_actions_bit_for_bit(tiny_smolvlm, bf16):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=bf16)).eval()
    inputs, noise = policy.prepare_inputs(make_batch()), torch.randn(2, 10, 7)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        ours = policy.model.sample_actions(inputs, noise)
        ctx = policy.model.observe(inputs)
        theirs = euler_integrate(lambda x, t: policy.model.head.velocity(ctx, x, t), noise, 10)
    assert torch.equal(ours, theirs)


@pytest.mark.usefixtures("bf16_native")
def test_the_constants_stay_float32_and_out_of_the_checkpoint(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=True))
    constants = dict(policy.model.constants.named_buffers())
    assert set(constants) == {"image_mean", "image_std", "euler_times"}
    assert all(t.dtype == torch.float32 for t in constants.values())  # under the bf16 cast of the weights
    assert next(policy.model.head.parameters()).dtype == torch.bfloat16
    assert not [k for k in policy.state_dict() if "constants" in k]  # golden checkpoints load strictly


@pytest.mark.parametrize("freeze", [0, 3], ids=["plain", "in_the_vlm_freeze_window"])
def test_a_training_step_reads_the_device_once(tiny_smolvlm, monkeypatch, freeze):
    """One fused value check of state, images and actions; the pass count's host copy drives the seeds and
    the freeze schedule, and the loss is read by lerobot-train, not by the policy."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm, vlm_freeze_steps=freeze)).train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    batch = make_batch()

    def step():
        loss, logged = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        return logged

    step()  # the first step reads the saved pass count once
    syncs = count_plugin_syncs(monkeypatch)
    assert step() == {}
    assert len(syncs) == 1 and "checks.py" in syncs[0], syncs
    assert int(policy.training_forward_passes) == policy.schedule.forward_passes() == 2


def test_the_host_count_follows_a_loaded_checkpoint(tiny_smolvlm):
    """A resume loads the saved count into the tensor: the host copy is read again, so seeds continue."""
    trained = SimVLAPolicy(make_config(tiny_smolvlm)).train()
    for _ in range(3):
        trained.forward(make_batch())
    fresh = SimVLAPolicy(make_config(tiny_smolvlm)).train()
    fresh.forward(make_batch())
    assert fresh.schedule.forward_passes() == 1
    fresh.load_state_dict(trained.state_dict())
    assert fresh.schedule.forward_passes() == 3
