"""Golden checkpoints: one tiny checkpoint per conditioning mode (tests/fixtures/golden_checkpoints/), saved
in today's format, with the actions it predicts for a fixed observation and noise. Every later change must
keep them bit-identical; re-pin a fixture only with the reason written here.

Each variant's `expected_actions.safetensors` was pinned on a Xeon with AMX. Float results differ in the last
bits between kinds of CPU, so `expected_actions.<cpu kind>.safetensors` pins the same observation and noise
on another kind (its metadata names the kind and the code: AuthenticAMD-AVX2, at 331c418, when a session
first ran on an AMD EPYC). A pin of this machine's kind is checked bit for bit; without one, the reference
pin within float rounding (conftest.assert_pinned).

History: made at commit 2af1acd (before the model moved into `SimVLAPolicy.model`), loaded since with the
weight-name mapping of that time and its actions checked unchanged; converted to today's names by loading
and re-saving (weights, config.json without the pre-release `compile_head`; processors and vlm/ unchanged)
when the pre-release compatibility code was removed. expected_actions.safetensors was kept as it was.
"""

from pathlib import Path

import pytest
import torch
from conftest import assert_pinned, cpu_kind
from safetensors.torch import load_file

from lerobot_policy_simvla import SimVLAPolicy

FIXTURES = Path(__file__).parent / "fixtures" / "golden_checkpoints"
VARIANTS = ["concat", "prefix_cache", "cross_attention", "adaln"]
TASKS = ["pick up the black bowl", "put it on the plate"]  # conftest.make_batch(batch_size=2)'s tasks


@pytest.mark.parametrize("variant", VARIANTS)
def test_golden_checkpoint_predicts_the_same_actions(variant):
    from lerobot.policies.factory import make_pre_post_processors

    path = FIXTURES / variant
    pin = path / f"expected_actions.{cpu_kind()}.safetensors"
    pin = pin if pin.exists() else path / "expected_actions.safetensors"
    expected = load_file(pin)
    policy = SimVLAPolicy.from_pretrained(path)  # strict: every weight must land
    assert int(policy.training_forward_passes) == 7
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    obs = {k: v for k, v in expected.items() if k.startswith("observation.")} | {"task": TASKS}
    actions = policy.predict_action_chunk(pre(obs), noise=expected["noise"])
    assert_pinned(actions, pin, "actions")
    assert_pinned(post(actions), pin, "unnormalized")


def test_processors_rebuilt_from_the_config_equal_the_saved_ones(tmp_path):
    """make_simvla_pre_post_processors, from the stats these checkpoints saved with LeRobot's own steps (the
    format before the checked steps), writes steps that load back with the same config and the same stats
    of their features, bit for bit (now in the pipeline JSON, not a stats file)."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_simvla import make_simvla_pre_post_processors
    from lerobot_policy_simvla.processor_simvla import load_stats_file

    path = FIXTURES / "concat"
    config = SimVLAPolicy.from_pretrained(path).config
    stats = load_stats_file(path / "policy_preprocessor_step_3_normalizer_processor.safetensors")
    for pipeline in make_simvla_pre_post_processors(config, stats):
        pipeline.save_pretrained(tmp_path)
    assert not list(tmp_path.glob("*.safetensors"))
    saved, rebuilt = (make_pre_post_processors(config, pretrained_path=str(p)) for p in (path, tmp_path))
    for old, new in zip(saved, rebuilt, strict=True):
        for a, b in zip(old.steps, new.steps, strict=True):
            assert {k: v for k, v in b.get_config().items() if k != "stats"} == a.get_config()
            held = {f"{k}.{n}": t for k, s in getattr(b, "_tensor_stats", {}).items() for n, t in s.items()}
            kept = {
                k: v for k, v in a.state_dict().items() if k.rsplit(".", 1)[0] in getattr(a, "features", {})
            }
            assert held.keys() == kept.keys() and all(torch.equal(held[k], kept[k]) for k in held)
