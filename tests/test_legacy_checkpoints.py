"""Checkpoints saved before the layout change (tests/fixtures/make_legacy_checkpoints.py, at commit 2af1acd)
still load, with their old weight names mapped, and predict bit-identical actions for the same observation
and noise. Later changes may re-pin these fixtures only with a reason written here."""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.checkpoint import upgrade_weight_names

FIXTURES = Path(__file__).parent / "fixtures" / "legacy_checkpoints"
VARIANTS = ["concat", "prefix_cache", "cross_attention", "adaln"]
TASKS = ["pick up the black bowl", "put it on the plate"]  # conftest.make_batch(batch_size=2)'s tasks


@pytest.mark.parametrize("variant", VARIANTS)
def test_legacy_checkpoint_predicts_the_same_actions(variant):
    from lerobot.policies.factory import make_pre_post_processors

    path = FIXTURES / variant
    expected = load_file(path / "expected_actions.safetensors")
    policy = SimVLAPolicy.from_pretrained(path)  # strict: every old weight must land under its new name
    assert int(policy.training_forward_passes) == 7  # the old `train_steps` buffer, renamed
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    obs = {k: v for k, v in expected.items() if k.startswith("observation.")} | {"task": TASKS}
    actions = policy.predict_action_chunk(pre(obs), noise=expected["noise"])
    assert torch.equal(actions, expected["actions"])
    assert torch.equal(post(actions), expected["unnormalized"])


def test_old_weight_names_map_onto_the_new_ones_and_new_names_pass_unchanged():
    old = load_file(FIXTURES / "concat" / "model.safetensors")
    assert "train_steps" in old and any(k.startswith("head.") for k in old)
    policy = SimVLAPolicy.from_pretrained(FIXTURES / "concat")
    assert set(upgrade_weight_names(old)) == set(policy.state_dict())
    assert set(upgrade_weight_names(policy.state_dict())) == set(policy.state_dict())


def test_processors_rebuilt_from_the_config_equal_the_saved_ones(tmp_path):
    """make_simvla_pre_post_processors (LeRobot's default factory + eps) writes the same files as before."""
    import json

    from lerobot_policy_simvla import make_simvla_pre_post_processors
    from lerobot_policy_simvla.processor_simvla import load_stats_file

    path = FIXTURES / "concat"
    config = SimVLAPolicy.from_pretrained(path).config
    stats = load_stats_file(path / "policy_preprocessor_step_3_normalizer_processor.safetensors")
    for pipeline in make_simvla_pre_post_processors(config, stats):
        pipeline.save_pretrained(tmp_path)
    for saved in path.glob("policy_*"):
        rebuilt = tmp_path / saved.name
        if saved.suffix == ".json":
            assert json.loads(rebuilt.read_text()) == json.loads(saved.read_text()), saved.name
        else:
            a, b = load_file(rebuilt), load_file(saved)
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), saved.name
