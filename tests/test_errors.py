"""Every bad input fails loudly, naming the problem and the fix, before any compute."""

import json
import logging
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import make_batch, make_config, run_cli
from safetensors.torch import load_file, save_file

from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy
from lerobot_policy_simvla.checks import FIX_CONSTANT_STATE, FIX_SAVED_STATS, PIXEL_TOLERANCE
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
    "no instruction": (lambda b: _drop(b, "task"), KeyError, "task.*default_task"),
    "numpy state": (
        lambda b: b | {"observation.state": b["observation.state"].numpy()},
        ValueError,
        "observation.state is a ndarray, not a torch.Tensor.*preprocessor",
    ),
    "integer state": (
        lambda b: b | {"observation.state": b["observation.state"].long()},
        ValueError,
        "observation.state has dtype torch.int64",
    ),
    "0-255 pixels as floats": (
        lambda b: b | {"observation.images.image": b["observation.images.image"] * 255},
        ValueError,
        r"values in \[.*\], expected \[0, 1\]: divide 0-255 pixels by 255",
    ),
    "pixels above 1 by more than resampling rounds": (
        lambda b: b | {"observation.images.image": b["observation.images.image"] + 0.01},
        ValueError,
        r"expected \[0, 1\]",
    ),
    "normalised pixels": (
        lambda b: b | {"observation.images.image": b["observation.images.image"] - 0.5},
        ValueError,
        r"expected \[0, 1\]",
    ),
    "image batch": (
        lambda b: b | {"observation.images.image": b["observation.images.image"][:1]},
        ValueError,
        "batch size 1, state has 2",
    ),
    "task count": (lambda b: b | {"task": ["one task"] * 3}, ValueError, "3 task strings for a batch of 2"),
    "a None task": (
        lambda b: b | {"task": ["pick it up", None]},
        ValueError,
        r"task\[1\] is None, not a string",
    ),
    "uint8 HWC frame": (
        lambda b: (
            b
            | {
                "observation.images.image": (b["observation.images.image"] * 255)
                .to(torch.uint8)
                .permute(0, 2, 3, 1)
            }
        ),
        ValueError,
        r"torch.uint8; .*frames.permute\(0, 3, 1, 2\).float\(\) / 255",
    ),
}


@pytest.mark.parametrize("case", BATCH_CASES)
def test_bad_observation(policy, case):
    corrupt, error, message = BATCH_CASES[case]
    calls = []
    policy.model.vlm.forward = lambda *a, **k: calls.append(1)  # would record any compute before the check
    with pytest.raises(error, match=message):
        policy.predict_action_chunk(corrupt(make_batch()))
    del policy.model.vlm.forward
    assert calls == []


def test_the_pixel_range_is_inclusive_at_its_tolerance_and_the_error_names_the_bad_camera(policy):
    batch = make_batch()
    edge = batch["observation.images.image"].clone()  # in range: it touches both bounds exactly
    edge[..., 0, 0], edge[..., 0, 1] = -PIXEL_TOLERANCE, 1 + PIXEL_TOLERANCE
    policy.predict_action_chunk(batch | {"observation.images.image": edge})
    second = batch["observation.images.image2"] + 0.01
    bad = {"observation.images.image": edge, "observation.images.image2": second}
    with pytest.raises(ValueError, match=r"^observation\.images\.image2 has values"):  # the second camera's
        policy.predict_action_chunk(batch | bad)


def test_action_dimension_mismatch_in_training(policy):
    batch = make_batch()
    with pytest.raises(ValueError, match="chunk_size, action dim"):
        policy.forward(batch | {"action": batch["action"][..., :6]})
    with pytest.raises(ValueError, match="NaN or inf"):
        policy.forward(batch | {"action": batch["action"] * float("inf")})
    with pytest.raises(ValueError, match=r"shape \(1, 10, 7\), expected \(2, 10, 7\) = \(batch size"):
        policy.forward(batch | {"action": batch["action"][:1]})
    with pytest.raises(ValueError, match=r"action_is_pad'\] has shape \(2, 9\), expected \(2, 10\)"):
        policy.forward(batch | {"action_is_pad": batch["action_is_pad"][:, :9]})
    with pytest.raises(KeyError, match="no 'action'"):
        policy.forward(_drop(batch, "action"))


def test_a_padding_mask_that_is_not_a_tensor(policy):
    batch = make_batch() | {"action_is_pad": [[False] * 10] * 2}
    with pytest.raises(ValueError, match=r"batch\['action_is_pad'\] has shape list"):
        policy.forward(batch)


def test_float64_actions_train_as_float32(policy):
    """A float64 chunk (e.g. from numpy) is cast, not refused: the loss is the float32 chunk's."""
    batch = make_batch()
    torch.manual_seed(0)
    loss32, _ = policy.forward(batch)
    torch.manual_seed(0)
    loss64, _ = policy.forward(batch | {"action": batch["action"].double()})
    assert loss64.dtype == torch.float32 and torch.equal(loss32, loss64)


def test_caller_noise_of_the_wrong_shape(policy):
    obs = _drop(_drop(make_batch(), "action"), "action_is_pad")
    with pytest.raises(
        ValueError, match=r"noise is \(2, 10, 6\).*expected a float tensor of shape \(2, 10, 7\)"
    ):
        policy.predict_action_chunk(obs, noise=torch.randn(2, 10, 6))
    with pytest.raises(ValueError, match="noise is .*torch.int64"):
        policy.predict_action_chunk(obs, noise=torch.zeros(2, 10, 7, dtype=torch.long))
    with pytest.raises(ValueError, match="noise is list, expected a float tensor"):
        policy.predict_action_chunk(obs, noise=[0.0] * 7)


def test_batch_size_changing_mid_chunk_is_refused(policy):
    obs = _drop(_drop(make_batch(), "action"), "action_is_pad")
    policy.reset()
    policy.select_action(obs)
    three = {k: (v[:1].expand(3, *v.shape[1:]) if torch.is_tensor(v) else [v[0]] * 3) for k, v in obs.items()}
    with pytest.raises(ValueError, match="batch size changed from 2 to 3.*reset"):
        policy.select_action(three)
    policy.reset()
    assert policy.select_action(three).shape == (3, 7)


def test_default_task_also_applies_when_the_task_key_is_absent(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, default_task="push the T")).eval()
    obs = _drop(_drop(_drop(make_batch(), "action"), "action_is_pad"), "task")
    ids = policy.prepare_inputs(obs).input_ids
    assert torch.equal(ids, policy.prepare_inputs(obs | {"task": ["push the T"] * 2}).input_ids)


def test_task_segment_out_of_range(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, task_segment=2)).eval()
    with pytest.raises(ValueError, match="task_segment=2 is out of range.*2 '@'-separated segment"):
        policy.prepare_inputs(make_batch() | {"task": ["中文@english"] * 2})


def test_config_errors_reach_the_user_through_lerobot_train(tmp_path):
    """draccus replaces the message with "Couldn't instantiate class SimVLAConfig"; ours is logged first."""
    proc = run_cli(
        "lerobot-train",
        "--policy.type=simvla",
        "--policy.head_depth=-1",
        "--dataset.repo_id=x/y",
        f"--output_dir={tmp_path / 'out'}",
        check=False,
        timeout=300,
    )
    assert proc.returncode != 0
    assert "head_depth=-1 is invalid: expected an int ≥ 1" in proc.stderr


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


def test_truncation_is_logged_from_the_first_token_cut_and_not_before(policy, caplog):
    limit, count = policy.config.tokenizer_max_length, policy.instruction_tokens.tokenizer
    words = next(n for n in range(1, 200) if len(count(" ".join(["pick"] * n))["input_ids"]) > limit)
    for n, cut in [(words - 1, False), (words, True)]:  # fits exactly / one token too many
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            policy.instruction_tokens.encode(" ".join(["pick"] * n))
        assert any("truncated" in r.message for r in caplog.records) == cut, n


def test_the_batchs_own_task_wins_over_default_task_and_pad_flags_are_no_cameras(tiny_smolvlm):
    """A dataset batch carries `<camera>_is_pad` flags (delta timestamps); they are not unknown cameras."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm, default_task="stack the blocks"))
    batch = make_batch() | {"observation.images.image_is_pad": torch.zeros(2, dtype=torch.bool)}
    ids = policy.prepare_inputs(batch).input_ids
    assert ids[0].tolist() == policy.instruction_tokens.encode(batch["task"][0])[0]  # not default_task's


def test_task_segments_and_the_default_task(tiny_smolvlm):
    """task_segment picks one "@"-separated part (negative indices count from the end); an empty part
    falls back to default_task, a non-empty one never does."""

    def tokens(config_overrides, task):
        policy = SimVLAPolicy(make_config(tiny_smolvlm, **config_overrides))
        return policy.instruction_tokens(task, 1, "cpu")[0].tolist()

    english = tokens({}, "put it on the plate")
    for segment in (-1, 1):
        assert tokens({"task_segment": segment}, "中文@put it on the plate") == english
    assert tokens({"task_segment": -2}, "put it on the plate@中文") == english
    with_default = {"task_segment": -1, "default_task": "put it on the plate"}
    assert tokens(with_default, "中文@") == english  # the English part is empty
    assert tokens(with_default, "中文@stack the blocks") == tokens({}, "stack the blocks")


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
        ({**STATS, "action": {"mean": torch.zeros(7), "std": torch.ones(6)}}, "shape"),  # std alone
        # finite in float64, inf in the float32 the normalizer divides by: every action would be 0
        ({**STATS, "action": {"mean": np.zeros(7), "std": np.full(7, 1e39)}}, "NaN or inf"),
    ],
)
def test_bad_normalization_stats(tiny_smolvlm, stats, message):
    with pytest.raises(ValueError, match=message) as err:
        make_simvla_pre_post_processors(make_config(tiny_smolvlm), stats)
    assert str(err.value).startswith(("stats for", "normalization stats"))  # no file to name: the dataset's


def test_constant_action_dims_are_allowed_with_a_warning(tiny_smolvlm, caplog):
    """A scripted expert that never rotates has std 0 there; the unnormalised output is exactly the
    constant."""
    stats = {**STATS, "action": {"mean": torch.ones(7), "std": torch.tensor([1.0, 1, 1, 0, 0, 0, 1])}}
    with caplog.at_level(logging.WARNING):
        _, post = make_simvla_pre_post_processors(make_config(tiny_smolvlm), stats)
    assert sum("[3, 4, 5]" in r.message for r in caplog.records) == 1  # once, of the dataset's stats
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        make_simvla_pre_post_processors(make_config(tiny_smolvlm), STATS)  # nothing constant: no warning
    assert not any("constant" in r.message for r in caplog.records)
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


def test_min_max_stats_are_checked_by_their_range(tiny_smolvlm):
    from lerobot.configs import NormalizationMode

    from lerobot_policy_simvla.checks import check_stats

    features = make_config(tiny_smolvlm).input_features
    state = {"observation.state": features["observation.state"]}
    min_max = {"STATE": NormalizationMode.MIN_MAX}
    with pytest.raises(ValueError, match="negative range"):  # max below min, though max > 0
        check_stats(
            state, min_max, {"observation.state": {"min": torch.full((8,), 2.0), "max": torch.ones(8)}}
        )
    with pytest.raises(ValueError, match="zero spread"):  # min == max ≠ 0
        check_stats(state, min_max, {"observation.state": {"min": torch.ones(8), "max": torch.ones(8)}})
    # a feature type absent from the mapping is not normalised: it needs no stats
    check_stats(features, min_max, {"observation.state": {"min": -torch.ones(8), "max": torch.ones(8)}})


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
        ({"prefix_cache": True, "conditioning": "adaln"}, "prefix_cache"),
        ({"head_depth": -1}, r"head_depth=-1 is invalid: expected an int ≥ 1"),
        ({"head_num_heads": 0}, r"head_num_heads=0 is invalid"),
        ({"head_hidden_size": 0}, r"head_hidden_size=0 is invalid"),
        (
            {"image_std": (0.2, 0.0, 0.2)},
            r"image_std=\(0.2, 0.0, 0.2\) is invalid: expected 3 finite floats > 0",
        ),
        ({"time_beta_alpha": 0.0}, r"time_beta_alpha=0.0 is invalid"),
        ({"time_beta_alpha": -1.5}, r"time_beta_alpha=-1.5 is invalid"),
        ({"action_target_offset": -1}, r"action_target_offset=-1 is invalid.*past"),
        ({"n_obs_steps": 2}, r"n_obs_steps=2 is invalid.*one observation"),
        ({"tokenizer_max_length": 0}, r"tokenizer_max_length=0 is invalid"),
        ({"normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD"}}, r"lacks \['ACTION'\]"),
        ({"normalization_eps": 0.0}, r"normalization_eps=0.0 is invalid"),
        ({"head_dropout": 1.0}, r"head_dropout=1.0 is invalid"),
        ({"head_time_dim": 31}, r"head_time_dim=31 is invalid: expected an even int"),
        ({"optimizer_betas": (0.9, 1.5)}, r"optimizer_betas=\(0.9, 1.5\) is invalid"),
        ({"optimizer_lr": 0.0}, r"optimizer_lr=0.0 is invalid"),
        ({"head_max_len": 10}, r"head_max_len=10 is invalid"),
        ({"camera_keys": []}, r"camera_keys=\[\] is invalid"),
        ({"dtype": "float8"}, r"dtype='float8' is invalid: expected 'auto'"),
        (
            {"dtype": "float16"},
            r"dtype='float16' is not a policy precision.*--accelerator.mixed_precision=fp16",
        ),
        ({"image_mean": 0.5}, r"image_mean=0.5 is invalid"),  # a rule that raises (len of a float) refuses
    ],
)
def test_bad_config(tiny_smolvlm, overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config(tiny_smolvlm, **overrides)


def test_limits_that_are_inclusive(tiny_smolvlm):
    """The edge values of the cross-field rules are valid: every action of the chunk may be executed."""
    assert make_config(tiny_smolvlm, n_action_steps=10).n_action_steps == 10  # = chunk_size


def test_empty_cameras_take_the_first_cameras_shape(tiny_smolvlm):
    from lerobot.configs import FeatureType, PolicyFeature

    config = make_config(tiny_smolvlm, empty_cameras=1)
    config.input_features["observation.images.image2"] = PolicyFeature(FeatureType.VISUAL, (3, 48, 64))
    config.validate_features()
    empty = config.input_features["observation.images.empty_camera_0"]
    first = config.input_features["observation.images.image"]
    assert empty == PolicyFeature(type=FeatureType.VISUAL, shape=first.shape) and first.shape != (
        3,
        48,
        64,
    )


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


def _refused_dtype(path):
    cfg = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps(cfg | {"dtype": "float16"}))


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
    # draccus says only "Couldn't instantiate class SimVLAConfig"; the file, the field and the reason lead
    "refused value in config.json": (_refused_dtype, r"^\S+/config\.json: dtype='float16' is not a policy"),
}


@pytest.mark.parametrize("case", CHECKPOINT_CASES)
def test_bad_checkpoint(saved, tmp_path, case):
    edit, message = CHECKPOINT_CASES[case]
    with pytest.raises(ValueError, match=message):
        SimVLAPolicy.from_pretrained(corrupted_copy(saved, tmp_path, edit))


def test_a_refused_value_in_config_json_reaches_the_user_through_lerobot_eval(saved, tiny_dataset, tmp_path):
    """lerobot-eval --policy.path parses config.json with draccus before any plugin code loads it, and draccus
    replaces the reason with "Couldn't instantiate class SimVLAConfig": the config logs its reason first."""
    path = corrupted_copy(saved, tmp_path, _refused_dtype)
    flags = ["--env.type=dataset_replay", "--env.repo_id=local/tiny", f"--env.root={tiny_dataset}"]
    flags += ["--env.episodes=[1]", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu"]
    proc = run_cli(
        "lerobot-eval", f"--policy.path={path}", *flags, f"--output_dir={tmp_path / 'eval'}", check=False
    )
    reason, lerobots = "dtype='float16' is not a policy precision", "Couldn't instantiate class SimVLAConfig"
    assert proc.returncode != 0 and lerobots in proc.stderr, proc.stderr[-3000:]
    assert reason in proc.stderr.split(lerobots)[0], proc.stderr[-3000:]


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


# --- saved processors of a checkpoint from before the checked steps (LeRobot's steps, a stats file each):
# checked when the policy loads (lerobot-eval then loads them unchecked). Today's steps check their own stats
# wherever they load: tests/test_processor_stats.py
def saved_with(policy, path, pipelines):
    """`policy` saved to `path`, with the processor `pipelines` beside it (as lerobot-train saves them)."""
    policy.save_pretrained(path)
    for pipeline in pipelines:
        pipeline.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def saved_with_processors(policy, tmp_path_factory):
    from lerobot.processor import make_default_pre_post_processors

    pipelines = make_default_pre_post_processors(policy.config, STATS)
    return saved_with(policy, tmp_path_factory.mktemp("ckpt_pp") / "p", pipelines)


PRE_STATS = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POST_STATS = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


def _edit_stats(file, fn):
    def edit(path):
        save_file(fn(load_file(path / file)), str(path / file))

    return edit


def _empty(file):
    return lambda path: (path / file).write_bytes(b"")


def _halve(file):
    return lambda path: (path / file).write_bytes(
        (path / file).read_bytes()[: (path / file).stat().st_size // 2]
    )


PROCESSOR_CASES = {
    "state stats removed": (
        _edit_stats(
            PRE_STATS, lambda sd: {k: v for k, v in sd.items() if not k.startswith("observation.state")}
        ),
        "observation.state.*missing",
    ),
    "action stats removed": (_edit_stats(POST_STATS, lambda sd: {}), "action.*missing"),
    "NaN std": (
        _edit_stats(POST_STATS, lambda sd: sd | {"action.std": sd["action.std"] * float("nan")}),
        "NaN",
    ),
    "zero state std": (
        _edit_stats(PRE_STATS, lambda sd: sd | {"observation.state.std": torch.zeros(8)}),
        "zero spread",
    ),
    "1-element stats": (
        _edit_stats(POST_STATS, lambda sd: {"action.mean": torch.zeros(1), "action.std": torch.ones(1)}),
        r"shape \(1,\), the feature has \(7,\)",
    ),
    "wrong dimension": (
        _edit_stats(PRE_STATS, lambda sd: sd | {"action.mean": torch.zeros(6), "action.std": torch.ones(6)}),
        r"shape \(6,\)",
    ),
    "zero-byte file": (_empty(PRE_STATS), "truncated or corrupt"),
    "truncated stats file": (_halve(POST_STATS), "truncated or corrupt"),
    "file missing": (lambda path: (path / POST_STATS).unlink(), "is missing"),
}


PROCESSOR_REASONS = {  # case: the file, the feature and the fix its message names in its first 300 characters
    "state stats removed": (PRE_STATS, "'observation.state'", FIX_SAVED_STATS),
    "action stats removed": (POST_STATS, "'action'", FIX_SAVED_STATS),
    "NaN std": (POST_STATS, "'action'", FIX_SAVED_STATS),
    "zero state std": (PRE_STATS, "'observation.state'", FIX_CONSTANT_STATE),
    "1-element stats": (POST_STATS, "'action'", FIX_SAVED_STATS),
    "wrong dimension": (PRE_STATS, "'action'", FIX_SAVED_STATS),
    "zero-byte file": (PRE_STATS, "", "re-download or re-save it"),  # no feature: the file does not parse
    "truncated stats file": (POST_STATS, "", "re-download or re-save it"),
    "file missing": (POST_STATS, "", "re-download it"),
}


@pytest.mark.parametrize("case", PROCESSOR_CASES)
def test_bad_saved_processors_fail_when_the_policy_loads(saved_with_processors, tmp_path, case):
    edit, message = PROCESSOR_CASES[case]
    path = corrupted_copy(saved_with_processors, tmp_path, edit)
    with pytest.raises((ValueError, FileNotFoundError), match=message) as err:
        SimVLAPolicy.from_pretrained(path)
    head = str(err.value)[:300]  # the reason first (today's steps: tests/test_processor_stats.py)
    assert all(part in head for part in PROCESSOR_REASONS[case]), str(err.value)


def test_intact_saved_processors_load(saved_with_processors):
    SimVLAPolicy.from_pretrained(saved_with_processors)


def test_saved_postprocessor_is_checked_without_a_preprocessor(saved_with_processors, tmp_path):
    def edit(path):
        (path / "policy_preprocessor.json").unlink()
        _edit_stats(POST_STATS, lambda sd: {})(path)

    with pytest.raises(ValueError, match="action.*missing"):
        SimVLAPolicy.from_pretrained(corrupted_copy(saved_with_processors, tmp_path, edit))


def _edit_normalizer_step(fn):
    def edit(path):
        spec = json.loads((path / "policy_preprocessor.json").read_text())
        step = next(s for s in spec["steps"] if s.get("registry_name") == "normalizer_processor")
        fn(step)
        (path / "policy_preprocessor.json").write_text(json.dumps(spec))

    return edit


def test_saved_processors_are_checked_with_their_own_mapping_and_features(saved_with_processors, tmp_path):
    """A normalizer saved with STATE → IDENTITY needs no state stats; one saved without a config falls
    back to the policy's features and mapping, and then needs them."""
    no_state_stats = _edit_stats(PRE_STATS, lambda sd: {k: v for k, v in sd.items() if "state" not in k})

    def identity_state(path):
        _edit_normalizer_step(lambda step: step["config"]["norm_map"].update(STATE="IDENTITY"))(path)
        no_state_stats(path)

    SimVLAPolicy.from_pretrained(corrupted_copy(saved_with_processors, tmp_path / "a", identity_state))

    def no_config(path):
        _edit_normalizer_step(lambda step: step.pop("config"))(path)
        no_state_stats(path)

    with pytest.raises(ValueError, match="observation.state.*missing"):
        SimVLAPolicy.from_pretrained(corrupted_copy(saved_with_processors, tmp_path / "b", no_config))


# --- today's processors (SimVLA's checked steps, a state file each): a stats file that is missing, empty or
# truncated names itself and the fix wherever it loads: with the policy (SimVLAPolicy.from_pretrained, so
# lerobot-eval and a resume) and on its own, through LeRobot's loader (make_pre_post_processors)
PRE_STATE, POST_STATE = "policy_preprocessor_step_3.safetensors", "policy_postprocessor_step_0.safetensors"


@pytest.fixture(scope="module")
def saved_with_checked_processors(policy, tmp_path_factory):
    pipelines = make_simvla_pre_post_processors(policy.config, STATS)
    return saved_with(policy, tmp_path_factory.mktemp("ckpt_checked") / "p", pipelines)


STATS_FILE_CASES = {  # case: the edit, the error, the file its message starts with, the fix it ends with
    "stats file empty": (_empty(PRE_STATE), ValueError, PRE_STATE, "re-download or re-save it"),
    "stats file truncated": (
        _halve(POST_STATE),
        ValueError,
        POST_STATE,
        "re-download or re-save it",
    ),
    "stats file missing": (
        lambda path: (path / PRE_STATE).unlink(),
        FileNotFoundError,
        PRE_STATE,
        "re-download it",
    ),
}


@pytest.mark.parametrize("case", STATS_FILE_CASES)
def test_a_bad_stats_file_names_itself_and_the_fix_through_either_loader(
    policy, saved_with_checked_processors, tmp_path, case
):
    from lerobot.policies.factory import make_pre_post_processors

    edit, error, file, fix = STATS_FILE_CASES[case]
    path = corrupted_copy(saved_with_checked_processors, tmp_path, edit)
    for load in (
        lambda: SimVLAPolicy.from_pretrained(path),
        lambda: make_pre_post_processors(policy.config, pretrained_path=str(path)),
    ):
        with pytest.raises(error) as err:
            load()
        message = str(err.value)
        assert message.startswith(str(path / file)) and message.endswith(fix), message


def test_lerobots_loader_names_a_bad_stats_file_in_a_process_that_built_no_policy(
    saved_with_checked_processors, tmp_path
):
    """The checked step, built by LeRobot's loader before it reads the step's state file, has that read's
    errors name the file (compat.load_step_state_naming_the_file): no SimVLA policy need be built first."""
    path = corrupted_copy(saved_with_checked_processors, tmp_path, _empty(PRE_STATE))
    script = (
        "from lerobot.processor import PolicyProcessorPipeline as P\n"
        f"P.from_pretrained({str(path)!r}, config_filename='policy_preprocessor.json')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"ValueError: {path / PRE_STATE} (the stats of policy_preprocessor.json's "), last
    assert last.endswith(
        "is truncated or corrupt (Error while deserializing header: header too small): "
        "re-download or re-save it"
    ), last


# --- paths ------------------------------------------------------------------------------------------------
def test_a_local_path_that_does_not_exist_says_so(tmp_path):
    for path in (tmp_path / "no_such_ckpt", "./outputs/train/typo", "outputs/train/run/checkpoints/last"):
        with pytest.raises(FileNotFoundError, match="does not exist"):
            SimVLAPolicy.from_pretrained(path)


def test_truncated_config_json(saved, tmp_path):
    def truncate(path):
        text = (path / "config.json").read_text()
        (path / "config.json").write_text(text[: len(text) // 2])

    with pytest.raises(ValueError, match="config.json is not valid JSON"):
        SimVLAPolicy.from_pretrained(corrupted_copy(saved, tmp_path, truncate))


def test_vlm_folder_without_tokenizer_files(saved, tmp_path):
    with pytest.raises(FileNotFoundError, match="tokenizer_config.json.*tokenizer"):
        SimVLAPolicy.from_pretrained(
            corrupted_copy(saved, tmp_path, lambda p: (p / "vlm" / "tokenizer_config.json").unlink())
        )
