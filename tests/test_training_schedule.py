"""The training schedule (training_schedule.py) on its own: a toy policy of plain torch modules, no LeRobot.

The policy-level tests (test_policy.py, test_train_cli.py, test_multiprocess.py, test_fine_tune.py) run the
same schedule through SimVLAPolicy and the real lerobot-train."""

import logging
from types import SimpleNamespace

import torch
from torch import nn

from lerobot_policy_simvla.training_schedule import TrainingSchedule


class ToyPolicy(nn.Module):
    """What the schedule reads of a policy: its config, its model's parameter names, its pass count."""

    def __init__(self, **config):
        super().__init__()
        defaults = dict(dtype="float32", vlm_freeze_steps=2, train_seed=0, vlm_lr_multiplier=0.1)
        self.config = SimpleNamespace(**(defaults | {"freeze_vlm": False} | config))
        head = {name: nn.Linear(2, 2) for name in ("action_encoder", "action_decoder", "blocks")}
        self.model = nn.ModuleDict({"head": nn.ModuleDict(head), "vlm": nn.Linear(2, 2)})
        self.register_buffer("training_forward_passes", torch.zeros((), dtype=torch.long))
        self.schedule = TrainingSchedule(self)


def trainable(policy) -> set[str]:
    """The modules whose parameters train."""
    return {n.rsplit(".", 1)[0] for n, p in policy.model.named_parameters() if p.requires_grad}


def test_inside_the_freeze_window_only_the_action_encoder_and_decoder_train():
    policy = ToyPolicy(vlm_freeze_steps=2)
    seen = []
    for _ in range(4):
        with policy.schedule.step(torch.device("cpu")):
            seen.append(trainable(policy))
    encoder_decoder = {"head.action_encoder", "head.action_decoder"}
    assert seen[:2] == [encoder_decoder] * 2
    assert seen[2:] == [encoder_decoder | {"head.blocks", "vlm"}] * 2
    assert int(policy.training_forward_passes) == 4 == policy.schedule.forward_passes()


def test_the_window_never_unfreezes_what_was_frozen_elsewhere():
    policy = ToyPolicy(vlm_freeze_steps=1)
    policy.model["vlm"].requires_grad_(False)  # freeze_vlm, or PEFT's frozen base weights
    for _ in range(3):
        with policy.schedule.step(torch.device("cpu")):
            pass
    assert trainable(policy) == {"head.action_encoder", "head.action_decoder", "head.blocks"}


def test_a_checkpoint_past_its_window_says_how_to_freeze_again(caplog):
    policy = ToyPolicy(vlm_freeze_steps=3)
    policy.training_forward_passes.fill_(5)  # as loaded from a checkpoint
    with caplog.at_level(logging.WARNING), policy.schedule.step(torch.device("cpu")):
        pass
    assert "set --policy.vlm_freeze_steps=8" in caplog.text
    assert "head.blocks" in trainable(policy)


def draws(policy, steps: int) -> list[float]:
    out = []
    for _ in range(steps):
        with policy.schedule.step(torch.device("cpu")):
            out.append(torch.rand(()).item())
    return out


def test_a_step_is_seeded_by_its_count_alone_and_leaves_the_global_rng_as_it_was():
    policy = ToyPolicy()
    torch.manual_seed(123)
    before = torch.get_rng_state()
    whole = draws(policy, 4)
    assert torch.equal(torch.get_rng_state(), before)  # forked: the global stream is untouched
    assert len(set(whole)) == 4  # each step its own seed
    resumed = ToyPolicy()
    resumed.training_forward_passes.fill_(2)  # a run resumed after 2 steps, whatever the global RNG says
    torch.manual_seed(999)
    assert draws(resumed, 2) == whole[2:]
    unseeded = ToyPolicy()
    unseeded.schedule.seed = None  # the global RNG, for a caller that seeds it (tests/fsdp2_probe.py)
    torch.manual_seed(5)
    first = draws(unseeded, 1)
    torch.manual_seed(5)
    assert first == [torch.rand(()).item()]


def test_train_seed_none_takes_the_seed_torch_had_when_the_policy_was_built():
    """lerobot-train seeds torch with --seed before it builds the policy (a resume with the run's own seed):
    train_seed=None follows that seed, an int is used whatever torch was seeded with."""
    torch.manual_seed(5)
    follows = ToyPolicy(train_seed=None)
    torch.manual_seed(6)  # after the build: not read
    assert follows.schedule.seed == 5 and draws(follows, 3) == draws(ToyPolicy(train_seed=5), 3)
    torch.manual_seed(7)
    assert draws(ToyPolicy(train_seed=None), 3) != draws(ToyPolicy(train_seed=5), 3)
    assert ToyPolicy(train_seed=3).schedule.seed == 3


def test_the_count_is_read_from_its_tensor_once_and_again_after_a_load():
    policy = ToyPolicy(vlm_freeze_steps=0)
    assert policy.schedule.forward_passes() == 0
    policy.training_forward_passes.fill_(7)  # not through the schedule: the host copy does not see it
    assert policy.schedule.forward_passes() == 0
    policy.schedule.reload()  # what the policy's load_state_dict hook calls
    assert policy.schedule.forward_passes() == 7
    with policy.schedule.step(torch.device("cpu")):
        pass
    assert policy.schedule.forward_passes() == 8 == int(policy.training_forward_passes)


def test_a_missing_vlm_lr_group_is_warned_once(caplog):
    policy = ToyPolicy(vlm_freeze_steps=0)
    with caplog.at_level(logging.WARNING):
        draws(policy, 3)
    assert caplog.text.count("the optimizer was not built from policy.get_optim_params()") == 1
    caplog.clear()
    built = ToyPolicy(vlm_freeze_steps=0)
    built.schedule.optimizer_has_vlm_group = True  # what get_optim_params sets
    with caplog.at_level(logging.WARNING):
        draws(built, 1)
    assert "get_optim_params" not in caplog.text
