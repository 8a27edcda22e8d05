"""Every bad input fails loudly, naming the problem and the fix, before any compute."""

import json
import logging
import shutil

import pytest
import torch
from conftest import make_batch, make_config
from safetensors.torch import load_file, save_file

from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy
from lerobot_policy_simvla.processor_simvla import make_simvla_pre_post_processors


@pytest.fixture(scope="module")
def policy(tiny_smolvlm):
    return SimVLAPolicy(make_config(tiny_smolvlm)).eval()


def _drop(batch, key):
    return {k: v for k, v in batch.items() if k != key}


BATCH_CASES = {
    "missing camera": (
        lambda b: _drop(b, "observation.images.image2"),
        KeyError,
        "observation.images.image2.*missing",
    ),
    "unknown camera": (
        lambda b: b | {"observation.images.top": b["observation.images.image"]},
        KeyError,
        "unknown camera.*observation.images.top.*rename_map",
    ),
    "image rank": (
        lambda b: b | {"observation.images.image": b["observation.images.image"][0]},
        ValueError,
        "B, 3, H, W",
    ),
    "image channels": (
        lambda b: b | {"observation.images.image": b["observation.images.image"][:, :1]},
        ValueError,
        "B, 3, H, W",
    ),
    "image dtype": (
        lambda b: b | {"observation.images.image": (b["observation.images.image"] * 255).to(torch.uint8)},
        ValueError,
        "float",
    ),
    "nan image": (
        lambda b: b | {"observation.images.image": b["observation.images.image"] * float("nan")},
        ValueError,
        "NaN or inf",
    ),
    "inf state": (lambda b: b | {"observation.state": b["observation.state"] / 0}, ValueError, "NaN or inf"),
    "state dim": (
        lambda b: b | {"observation.state": b["observation.state"][:, :6]},
        ValueError,
        r"expected \(B, 8\)",
    ),
    "empty instruction": (lambda b: b | {"task": ["", "  "]}, ValueError, "empty instruction.*default_task"),
    "no instruction": (lambda b: _drop(b, "task"), KeyError, "task"),
}


@pytest.mark.parametrize("case", BATCH_CASES)
def test_bad_observation(policy, case):
    corrupt, error, message = BATCH_CASES[case]
    calls = []
    policy.model.vlm.encode = lambda *a, **k: calls.append(1)  # would record any compute before the check
    with pytest.raises(error, match=message):
        policy.predict_action_chunk(corrupt(make_batch()))
    del policy.model.vlm.encode
    assert calls == []


def test_action_dimension_mismatch_in_training(policy):
    batch = make_batch()
    with pytest.raises(ValueError, match="chunk_size, action dim"):
        policy.forward(batch | {"action": batch["action"][..., :6]})
    with pytest.raises(ValueError, match="NaN or inf"):
        policy.forward(batch | {"action": batch["action"] * float("inf")})


def test_rename_map_maps_an_env_camera_onto_the_policy_camera(policy):
    pre, _ = make_simvla_pre_post_processors(
        policy.config,
        {
            "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
            "action": {"mean": torch.zeros(7), "std": torch.ones(7)},
        },
    )
    pre.steps[0].rename_map = {"observation.images.top": "observation.images.image2"}
    batch = make_batch()
    batch["observation.images.top"] = batch.pop("observation.images.image2")
    assert policy.predict_action_chunk(pre(batch)).shape == (2, 10, 7)


def test_truncation_is_logged_once(policy, caplog):
    long_task = "pick up the black bowl " * 10
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            policy.prepare_inputs(make_batch() | {"task": [long_task, long_task]})
    assert sum("truncated" in r.message for r in caplog.records) == 1


STATS = {
    "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
    "action": {"mean": torch.zeros(7), "std": torch.ones(7)},
}


@pytest.mark.parametrize(
    "stats,message",
    [
        (None, "stats.*missing"),
        ({"action": STATS["action"]}, "observation.state.*missing"),
        ({**STATS, "action": {"mean": torch.zeros(7)}}, "action.*missing"),
        (
            {**STATS, "observation.state": {"mean": torch.zeros(8), "std": torch.zeros(8)}},
            "zero spread in dims",
        ),
        ({**STATS, "action": {"mean": torch.zeros(7), "std": -torch.ones(7)}}, "negative std"),
        ({**STATS, "action": {"mean": torch.full((7,), float("nan")), "std": torch.ones(7)}}, "NaN or inf"),
        ({**STATS, "action": {"mean": torch.zeros(6), "std": torch.ones(6)}}, "shape"),
    ],
)
def test_bad_normalization_stats(tiny_smolvlm, stats, message):
    with pytest.raises(ValueError, match=message):
        make_simvla_pre_post_processors(make_config(tiny_smolvlm), stats)


def test_constant_action_dims_are_allowed_with_a_warning(tiny_smolvlm, caplog):
    """A scripted expert that never rotates has std 0 there; the unnormalised output is exactly the
    constant."""
    stats = {**STATS, "action": {"mean": torch.ones(7), "std": torch.tensor([1.0, 1, 1, 0, 0, 0, 1])}}
    with caplog.at_level(logging.WARNING):
        _, post = make_simvla_pre_post_processors(make_config(tiny_smolvlm), stats)
    assert any("[3, 4, 5]" in r.message for r in caplog.records)
    assert torch.equal(post(torch.full((1, 7), 0.3))[0, 3:6], torch.ones(3))


def test_quantile_normalization_needs_quantiles(tiny_smolvlm):
    from lerobot.configs import NormalizationMode

    mapping = {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.QUANTILES,
        "ACTION": NormalizationMode.QUANTILES,
    }
    config = make_config(tiny_smolvlm, normalization_mapping=mapping)
    with pytest.raises(ValueError, match="q01"):
        make_simvla_pre_post_processors(config, STATS)
    quantiles = {
        k: {"q01": -torch.ones(v["mean"].shape), "q99": torch.ones(v["mean"].shape)} for k, v in STATS.items()
    }
    make_simvla_pre_post_processors(config, quantiles)


def test_identity_normalization_needs_no_stats_on_purpose(tiny_smolvlm):
    from lerobot.configs import NormalizationMode

    config = make_config(
        tiny_smolvlm,
        normalization_mapping={
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        },
    )
    make_simvla_pre_post_processors(config, None)  # the paper's "normalization off" ablation


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"n_action_steps": 11}, "n_action_steps"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"head_hidden_size": 30}, "divisible"),
        ({"conditioning": "film"}, "conditioning"),
        ({"head_size": "medium"}, "head_size"),
        ({"scheduler": "linear"}, "scheduler"),
        ({"context_attends_actions": False, "conditioning": "adaln"}, "context_attends_actions"),
    ],
)
def test_bad_config(tiny_smolvlm, overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config(tiny_smolvlm, **overrides)


def test_image_size_the_backbone_cannot_take(tiny_smolvlm):
    with pytest.raises(ValueError, match="multiple of 16"):
        SimVLAPolicy(make_config(tiny_smolvlm, image_size=60))
    with pytest.raises(ValueError, match="exceeds"):
        SimVLAPolicy(make_config(tiny_smolvlm, image_size=128))


@pytest.fixture(scope="module")
def saved(policy, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "p"
    policy.save_pretrained(path)
    return path


def corrupted_copy(saved, tmp_path, edit):
    path = tmp_path / "broken"
    shutil.copytree(saved, path)
    edit(path)
    return path


def _edit_weights(fn):
    def edit(path):
        sd = load_file(path / "model.safetensors")
        save_file(fn(sd), str(path / "model.safetensors"))

    return edit


def _truncate(path):
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])


def _retype(path):
    cfg = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps(cfg | {"type": "act"}))


CHECKPOINT_CASES = {
    "unknown type": (_retype, "type 'act'"),
    "missing key": (
        _edit_weights(lambda sd: {k: v for k, v in sd.items() if k != "model.head.norm.bias"}),
        "missing weights.*model.head.norm.bias",
    ),
    "unexpected key": (
        _edit_weights(lambda sd: sd | {"model.head.extra": torch.zeros(2)}),
        "unexpected weights.*model.head.extra",
    ),
    "wrong shape": (_edit_weights(lambda sd: sd | {"model.head.norm.bias": torch.zeros(5)}), "shapes"),
    "truncated file": (_truncate, "truncated or corrupt"),
}


@pytest.mark.parametrize("case", CHECKPOINT_CASES)
def test_bad_checkpoint(saved, tmp_path, case):
    edit, message = CHECKPOINT_CASES[case]
    with pytest.raises(ValueError, match=message):
        SimVLAPolicy.from_pretrained(corrupted_copy(saved, tmp_path, edit))


def test_partial_loading_is_an_explicit_opt_out(saved, tmp_path, caplog):
    path = corrupted_copy(saved, tmp_path, CHECKPOINT_CASES["unexpected key"][0])
    with caplog.at_level(logging.WARNING):
        SimVLAPolicy.from_pretrained(path, strict=False)
    assert any("model.head.extra" in r.message for r in caplog.records)


def test_checkpoint_features_that_do_not_match_the_weights(saved):
    from lerobot.configs import FeatureType, PolicyFeature

    config = SimVLAConfig.from_pretrained(saved)
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    with pytest.raises(ValueError, match="shapes"):
        SimVLAPolicy.from_pretrained(saved, config=config)
