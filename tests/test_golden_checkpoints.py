"""Golden checkpoints: one tiny checkpoint per conditioning mode and one SimVLA 2.0
(tests/fixtures/golden_checkpoints/), saved in today's format, with the actions it predicts for a fixed
observation and noise. Every later change must keep them bit-identical; re-pin a fixture only with the reason
written here.

Each variant's `expected_actions.safetensors` was pinned on a Xeon with AMX (its metadata, added later without
touching a tensor: cpu GenuineIntel-AVX512-AMX, code 2af1acd). Float results differ in the last bits between
kinds of CPU, so `expected_actions.<cpu kind>.safetensors` pins the same observation and noise on another kind
(its metadata names the kind and the code): AuthenticAMD-AVX2 at 331c418, when a session first ran on an AMD
EPYC, and AuthenticAMD-AVX512-AVX512BF16 at c3f6174, made with that revision's code on an AMD EPYC of family
26 (Zen 5). A pin is checked bit for bit on the kind its metadata names, and within float rounding on any
other (conftest.pin_for_this_cpu, conftest.assert_pinned, conftest.cpu_kind: a Xeon without AMX is another
kind than one with it).

History: made at commit 2af1acd (before the model moved into `SimVLAPolicy.model`), loaded since with the
weight-name mapping of that time and its actions checked unchanged; converted to today's names by loading
and re-saving (weights, config.json without the pre-release `compile_head`; processors and vlm/ unchanged)
when the pre-release compatibility code was removed. expected_actions.safetensors was kept as it was.
simvla2: made with 1441d22's model code on an AMD EPYC of family 25 (Zen 3; its reference pin is that kind's):
the tiny SigLIP and WordPiece policy (conftest.make_simvla2_config, chunk_size 4, mask_padding on) trained 7
passes with AdamW on make_batch, through its freeze window (2 passes) and language dropout (0.5). Its
AuthenticAMD-AVX512-AVX512BF16 pin: the same observation and noise at 8a92b0f on a Zen 5 EPYC, within 5e-7 of
the reference pin there.
"""

from pathlib import Path

import pytest
import torch
from conftest import assert_pinned, pin_for_this_cpu
from safetensors.torch import load_file

from lerobot_policy_simvla import SimVLA2Policy, SimVLAPolicy

FIXTURES = Path(__file__).parent / "fixtures" / "golden_checkpoints"
VARIANTS = ["concat", "prefix_cache", "cross_attention", "adaln", "simvla2"]
TASKS = ["pick up the black bowl", "put it on the plate"]  # conftest.make_batch(batch_size=2)'s tasks


@pytest.mark.parametrize("variant", VARIANTS)
def test_golden_checkpoint_predicts_the_same_actions(variant):
    from lerobot.policies.factory import make_pre_post_processors

    path = FIXTURES / variant
    pin = pin_for_this_cpu(path / "expected_actions.safetensors")
    expected = load_file(pin)
    policy_class = SimVLA2Policy if variant == "simvla2" else SimVLAPolicy
    policy = policy_class.from_pretrained(path)  # strict: every weight must land
    assert int(policy.training_forward_passes) == 7
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    obs = {k: v for k, v in expected.items() if k.startswith("observation.")} | {"task": TASKS}
    actions = policy.predict_action_chunk(pre(obs), noise=expected["noise"])
    assert_pinned(actions, pin, "actions")
    assert_pinned(post(actions), pin, "unnormalized")


def test_processors_rebuilt_from_the_config_equal_the_saved_ones(tmp_path):
    """make_simvla_pre_post_processors, from the stats these checkpoints saved with LeRobot's own steps (the
    format before the checked steps), writes steps that load back with the same config and the same stats,
    bit for bit, in state files as LeRobot's."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_simvla import make_simvla_pre_post_processors
    from lerobot_policy_simvla.processor_simvla import load_stats_file

    path = FIXTURES / "concat"
    config = SimVLAPolicy.from_pretrained(path).config
    stats = load_stats_file(path / "policy_preprocessor_step_3_normalizer_processor.safetensors")
    for pipeline in make_simvla_pre_post_processors(config, stats):
        pipeline.save_pretrained(tmp_path)
    assert sorted(f.name for f in tmp_path.glob("*.safetensors")) == [
        "policy_postprocessor_step_0.safetensors",
        "policy_preprocessor_step_3.safetensors",
    ]
    saved, rebuilt = (make_pre_post_processors(config, pretrained_path=str(p)) for p in (path, tmp_path))
    for old, new in zip(saved, rebuilt, strict=True):
        for a, b in zip(old.steps, new.steps, strict=True):
            assert b.get_config() == a.get_config()
            held, kept = b.state_dict(), a.state_dict()
            assert held.keys() == kept.keys() and all(torch.equal(held[k], kept[k]) for k in held)


def test_a_renamed_field_of_an_old_checkpoint_loads_under_its_new_name(tmp_path, caplog):
    """These checkpoints predate `prefix_cache` (then `context_attends_actions`, negated). LeRobot's loaders
    parse config.json with draccus before any plugin code runs (lerobot-eval's --policy.path among them):
    the old field still parses, moves to the new one with a warning that names it, and a re-save writes the
    new name (the old one as null)."""
    import json

    from draccus.utils import ParsingError
    from lerobot.configs import PreTrainedConfig

    for variant, cached in (("prefix_cache", True), ("concat", False)):
        assert "prefix_cache" not in json.loads((FIXTURES / variant / "config.json").read_text())
        with caplog.at_level("WARNING"):
            config = PreTrainedConfig.from_pretrained(FIXTURES / variant)
        assert config.prefix_cache is cached and config.context_attends_actions is None
        assert "context_attends_actions is now prefix_cache" in caplog.text
        config.save_pretrained(tmp_path / variant)
        saved = json.loads((tmp_path / variant / "config.json").read_text())
        assert saved["prefix_cache"] is cached and saved["context_attends_actions"] is None
        caplog.clear()
        assert PreTrainedConfig.from_pretrained(tmp_path / variant).prefix_cache is cached
        assert "context_attends_actions" not in caplog.text  # no warning for a config saved today
    with pytest.raises(ParsingError) as err:  # draccus's, around the config's ValueError
        PreTrainedConfig.from_pretrained(FIXTURES / "concat", cli_overrides=["--prefix_cache=true"])
    assert "disagree: keep only prefix_cache" in str(err.value.__cause__)


def test_a_renamed_field_warns_once_per_load(caplog):
    """lerobot-eval parses config.json, then hands that config to from_pretrained, which reads the file
    again as the saved config to check against: the rename is one warning, not two. So is a load given no
    config (one parse, whose copy is the config)."""
    from lerobot.configs import PreTrainedConfig

    path, warning = FIXTURES / "concat", "context_attends_actions is now prefix_cache"
    with caplog.at_level("WARNING"):
        SimVLAPolicy.from_pretrained(path, config=PreTrainedConfig.from_pretrained(path))
    assert caplog.text.count(warning) == 1
    caplog.clear()
    with caplog.at_level("WARNING"):
        policy = SimVLAPolicy.from_pretrained(path)
    assert caplog.text.count(warning) == 1 and policy.config.prefix_cache is False
