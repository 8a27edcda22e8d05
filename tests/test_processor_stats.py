"""Saved normalisation stats are checked wherever the processors load (issue 22, item 7; issue 33, item 6).

The (un)normalizer SimVLA saves keeps its stats where LeRobot keeps them, in the step's safetensors state
file, and checks them whenever they reach it: from its constructor (the dataset's, lerobot-train's
overrides) and from the state file (`load_state_dict`), so LeRobot's own loaders
(`make_pre_post_processors(pretrained_path=...)`, `PolicyProcessorPipeline.from_pretrained`) refuse broken
stats with the reason first. Two older formats still load and are checked: the checked steps with their
stats in the pipeline JSON, and LeRobot's own steps (checked by `check_saved_processors` when the policy
loads). Real LeRobot pipelines, saved to and loaded from disk.
"""

import json
import math
import shutil
import subprocess
import sys

import pytest
import torch
from conftest import make_config, run_cli
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyProcessorPipeline,
    make_default_pre_post_processors,
)
from safetensors.torch import load_file, save_file

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.checks import FIX_CONSTANT_STATE, FIX_SAVED_STATS
from lerobot_policy_simvla.processor_simvla import (
    check_saved_processors,
    load_stats_file,
    make_simvla_pre_post_processors,
)

PRE, POST = "policy_preprocessor.json", "policy_postprocessor.json"
STATE = {PRE: "policy_preprocessor_step_3.safetensors", POST: "policy_postprocessor_step_0.safetensors"}
EPS = 1e-3  # not LeRobot's default, so a step that lost it would show
g = torch.Generator().manual_seed(0)
STATS = {  # float32 values with all mantissa bits in use: the JSON round trip must keep each bit
    "observation.state": {"mean": torch.randn(8, generator=g), "std": torch.rand(8, generator=g) + 0.1},
    "action": {"mean": torch.randn(7, generator=g), "std": torch.rand(7, generator=g) + 0.1},
}


@pytest.fixture(scope="module")
def config():
    return make_config("unused-vlm", normalization_eps=EPS)  # processors never touch the VLM


def _save(pipelines, path):
    for pipeline in pipelines:
        pipeline.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def saved(config, tmp_path_factory):
    return _save(make_simvla_pre_post_processors(config, STATS), tmp_path_factory.mktemp("pp"))


def _batch():
    g = torch.Generator().manual_seed(1)
    return {
        "observation.state": 3 * torch.randn(2, 8, generator=g),
        "action": torch.randn(2, 10, 7, generator=g),
        "task": ["pick", "place"],
    }


def _read_stats(file) -> dict:
    return {k: {n: t.tolist() for n, t in v.items()} for k, v in load_stats_file(file).items()}


def _write_stats(file, stats: dict) -> None:
    flat = {f"{k}.{n}": torch.tensor(v, dtype=torch.float32) for k, s in stats.items() for n, v in s.items()}
    save_file(flat, str(file))


def _edit(file, fn):
    """Edit the stats in the state file of `file`'s (un)normalizer."""

    def edit(path):
        stats = _read_stats(path / STATE[file])
        fn(stats)
        _write_stats(path / STATE[file], stats)

    return edit


def _set(key, **values):
    return lambda stats: stats[key].update(values)


CASES = {  # file edited, edit, what the message says (after the file's name)
    "zero state std": (PRE, _set("observation.state", std=[0.0] * 8), "zero spread in dims"),
    "NaN action stats": (POST, _set("action", std=[math.nan] * 7), "NaN or inf: " + FIX_SAVED_STATS),
    "missing state stats": (PRE, lambda s: s.pop("observation.state"), r"'observation.state' \(MEAN_STD\)"),
    "missing action stats": (POST, lambda s: s.pop("action"), r"for 'action' \(MEAN_STD\) are missing"),
    "1-element mean": (POST, _set("action", mean=[0.0]), r"shape \(1,\), the feature has \(7,\): re-save"),
    "wrong dimension": (PRE, _set("action", mean=[0.0] * 6, std=[1.0] * 6), r"shape \(6,\), the feature"),
}


def _broken(saved, tmp_path, case):
    """A copy of `saved` with `case`'s stats edit, its file, and the message LeRobot's loaders give."""
    file, fn, message = CASES[case]
    path = tmp_path / "broken"
    shutil.copytree(saved, path)
    _edit(file, fn)(path)
    return path, file, f"^the stats file of {file}'s \\w+: .*{message}"


@pytest.mark.parametrize("case", CASES)
def test_make_pre_post_processors_refuses_broken_saved_stats(config, saved, tmp_path, case):
    path, _, message = _broken(saved, tmp_path, case)
    with pytest.raises(ValueError, match=message):
        make_pre_post_processors(config, pretrained_path=str(path))


@pytest.mark.parametrize("case", CASES)
def test_pipeline_from_pretrained_refuses_broken_saved_stats(saved, tmp_path, case):
    path, file, message = _broken(saved, tmp_path, case)
    with pytest.raises(ValueError, match=message):
        PolicyProcessorPipeline.from_pretrained(path, config_filename=file)


@pytest.mark.parametrize("case", CASES)
def test_a_resume_with_lerobot_trains_overrides_refuses_broken_saved_stats(config, saved, tmp_path, case):
    """lerobot-train --resume overrides features and norm_map, not the stats: the saved ones are used."""
    path, file, message = _broken(saved, tmp_path, case)
    key = "normalizer_processor" if file == PRE else "unnormalizer_processor"
    features = {**config.input_features, **config.output_features} if file == PRE else config.output_features
    overrides = {key: {"features": features, "norm_map": config.normalization_mapping}}
    with pytest.raises(ValueError, match=message):
        PolicyProcessorPipeline.from_pretrained(path, config_filename=file, overrides=overrides)


# --- the reason first: the file, the feature and the fix within the first 300 characters ------------------
REASONS = {  # case: the feature and the fix its message names
    "zero state std": ("'observation.state'", FIX_CONSTANT_STATE),
    "NaN action stats": ("'action'", FIX_SAVED_STATS),
    "missing state stats": ("'observation.state'", FIX_SAVED_STATS),
    "missing action stats": ("'action'", FIX_SAVED_STATS),
    "1-element mean": ("'action'", FIX_SAVED_STATS),
    "wrong dimension": ("'action'", FIX_SAVED_STATS),
}


def assert_reason_first(message: str, file: str, feature: str, fix: str) -> None:
    head = message[:300]
    assert file in head and feature in head and fix in head, f"{len(message)} characters: {message[:600]}"


@pytest.fixture(scope="module")
def checkpoint(tiny_smolvlm, tmp_path_factory):
    """A policy checkpoint with the checked processors, as lerobot-train saves it."""
    config = make_config(tiny_smolvlm)
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    SimVLAPolicy(config).save_pretrained(path)
    return _save(make_simvla_pre_post_processors(config, STATS), path)


@pytest.mark.parametrize("case", REASONS)
def test_loading_the_policy_refuses_broken_saved_stats_reason_first(checkpoint, tmp_path, case):
    """SimVLAPolicy.from_pretrained checks the saved stats before LeRobot's loader builds the steps, and
    lerobot-eval, lerobot-rollout, the policy server and a resume load the policy before the processors:
    their error is this one, not LeRobot's wrapper around it."""
    path, file, _ = _broken(checkpoint, tmp_path, case)
    with pytest.raises(ValueError, match=f"{STATE[file]}: .*{CASES[case][2]}") as err:
        SimVLAPolicy.from_pretrained(path)
    assert_reason_first(str(err.value), STATE[file], *REASONS[case])


def test_lerobot_eval_of_broken_saved_stats_ends_with_the_reason(checkpoint, tiny_dataset, tmp_path):
    path, file, _ = _broken(checkpoint, tmp_path, "zero state std")
    flags = ["--env.type=dataset_replay", "--env.repo_id=local/tiny", f"--env.root={tiny_dataset}"]
    flags += ["--env.episodes=[1]", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu"]
    proc = run_cli(
        "lerobot-eval", f"--policy.path={path}", *flags, f"--output_dir={tmp_path / 'eval'}", check=False
    )
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]  # what a user reads: the raised error's line
    assert last.startswith(f"ValueError: {path / STATE[file]}: stats for 'observation.state'"), last[:600]
    assert_reason_first(last, STATE[file], *REASONS["zero state std"])


@pytest.mark.parametrize("case", REASONS)
def test_lerobots_own_loaders_refuse_broken_saved_stats_reason_first(config, saved, tmp_path, case):
    """`make_pre_post_processors(cfg, pretrained_path=...)` and `PolicyProcessorPipeline.from_pretrained`
    called directly run no code of the plugin's before the steps. LeRobot wraps a step constructor's error
    after the step's whole saved config, but passes on `load_state_dict`'s as it is: the stats, checked
    there, give their reason first."""
    path, file, _ = _broken(saved, tmp_path, case)
    for load in (
        lambda: make_pre_post_processors(config, pretrained_path=str(path)),
        lambda: PolicyProcessorPipeline.from_pretrained(path, config_filename=file),
    ):
        with pytest.raises(ValueError) as err:
            load()
        assert_reason_first(str(err.value), file, *REASONS[case])


def test_a_step_that_loaded_no_stats_refuses_its_first_call(config, saved, tmp_path):
    """A pipeline JSON whose (un)normalizer names no state file builds without stats: LeRobot's step would
    then pass the state through un-normalised; the checked one refuses at its first call."""
    path = tmp_path / "no_state_file"
    shutil.copytree(saved, path)
    spec = json.loads((path / PRE).read_text())
    del spec["steps"][3]["state_file"]
    (path / PRE).write_text(json.dumps(spec))
    pre = PolicyProcessorPipeline.from_pretrained(path, config_filename=PRE)
    with pytest.raises(ValueError, match=f"^{PRE} .*loaded no stats.*'observation.state' .*are missing"):
        pre(_batch())
    with pytest.raises(ValueError, match=f"{PRE}: its \\(un\\)normalizer step names no stats file"):
        check_saved_processors(path, config)


def test_loading_imports_the_checked_steps_without_the_plugin_imported_first(saved, tmp_path):
    path, _, _ = _broken(saved, tmp_path, "zero state std")
    script = (
        "import sys\n"
        "from lerobot.processor import PolicyProcessorPipeline\n"
        "assert 'lerobot_policy_simvla' not in sys.modules\n"
        f"PolicyProcessorPipeline.from_pretrained({str(path)!r}, config_filename={PRE!r})\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert (
        proc.returncode != 0 and f"{PRE}'s normalizer_processor: stats for 'observation.state'" in proc.stderr
    )


def test_a_good_pipeline_round_trips_bit_identical_to_lerobots_steps(config, saved):
    """Loaded from disk, the checked steps give LeRobot's own steps' outputs, at the config's eps, bit for
    bit; the stats are in the state files, as LeRobot's, not in the JSON."""
    assert sorted(p.name for p in saved.iterdir()) == sorted([POST, PRE, *STATE.values()])
    assert all(
        "stats" not in step["config"]
        for f in (PRE, POST)
        for step in json.loads((saved / f).read_text())["steps"]
    )
    ref_pre, ref_post = make_default_pre_post_processors(config, STATS)
    ref_pre.steps[3].eps = ref_post.steps[0].eps = EPS
    built = make_simvla_pre_post_processors(config, STATS)
    for pre, post in (built, make_pre_post_processors(config, pretrained_path=str(saved))):
        assert pre.steps[3].eps == EPS
        out, ref = pre(_batch()), ref_pre(_batch())
        for key in ("observation.state", "action"):
            assert torch.equal(out[key], ref[key]), key
        actions = _batch()["action"]
        assert torch.equal(post(actions), ref_post(actions))
        for step in (pre.steps[3], post.steps[0]):
            assert all(
                torch.equal(step._tensor_stats[k][n], STATS[k][n])
                for k in step._tensor_stats
                for n in STATS[k]
            )


def test_an_int_state_normalises_as_the_same_values_in_float32(saved):
    pre = PolicyProcessorPipeline.from_pretrained(saved, config_filename=PRE)
    state = torch.arange(-8, 8).reshape(2, 8)
    as_int = pre({"observation.state": state, "task": ["a", "b"]})["observation.state"]
    as_float = pre({"observation.state": state.float(), "task": ["a", "b"]})["observation.state"]
    assert as_int.dtype == torch.float32 and torch.equal(as_int, as_float)
    # LeRobot's own step casts its stats to the input's dtype (the reason for the float32 path)
    step = pre.steps[3]
    lerobot_step = NormalizerProcessorStep(step.features, step.norm_map, stats=STATS, eps=EPS)
    assert not torch.equal(lerobot_step._apply_transform(state, "observation.state", "STATE"), as_float)


def test_a_uint8_frame_of_an_identity_feature_passes_as_given(saved):
    """Only normalised features are cast to float32; an IDENTITY one (the cameras) keeps its dtype."""
    pre = PolicyProcessorPipeline.from_pretrained(saved, config_filename=PRE)
    frame = torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8)
    out = pre({"observation.state": torch.zeros(2, 8), "observation.images.image": frame, "task": ["a", "b"]})
    assert out["observation.images.image"].dtype == torch.uint8
    assert torch.equal(out["observation.images.image"], frame)


def test_stats_passed_as_an_override_are_applied_and_checked(config, saved):
    """lerobot-train --policy.path (fine-tuning) passes the new dataset's stats under the steps' names."""
    new = {k: {"mean": v["mean"] + 1, "std": v["std"] * 2} for k, v in STATS.items()}
    pre = PolicyProcessorPipeline.from_pretrained(
        saved, config_filename=PRE, overrides={"normalizer_processor": {"stats": new}}
    )
    post = PolicyProcessorPipeline.from_pretrained(
        saved, config_filename=POST, overrides={"unnormalizer_processor": {"stats": new}}
    )
    state, action = _batch()["observation.state"], _batch()["action"]
    s, a = new["observation.state"], new["action"]
    assert torch.equal(pre(_batch())["observation.state"], (state - s["mean"]) / (s["std"] + EPS))
    assert torch.equal(post.process_action(action), action * a["std"] + a["mean"])
    bad = new | {"observation.state": {"mean": torch.zeros(8), "std": torch.zeros(8)}}
    with pytest.raises(ValueError, match=f"{PRE}: stats for 'observation.state' have zero spread"):
        PolicyProcessorPipeline.from_pretrained(
            saved, config_filename=PRE, overrides={"normalizer_processor": {"stats": bad}}
        )


# --- checkpoints saved before the checked steps: LeRobot's steps and a safetensors stats file ------------
LEGACY_STATE = "policy_preprocessor_step_3_normalizer_processor.safetensors"


@pytest.fixture(scope="module")
def legacy(config, tmp_path_factory):
    path = _save(make_default_pre_post_processors(config, STATS), tmp_path_factory.mktemp("legacy"))
    assert json.loads((path / PRE).read_text())["steps"][3]["registry_name"] == "normalizer_processor"
    return path


def test_a_legacy_checkpoint_still_loads_and_is_checked_by_check_saved_processors(config, legacy, tmp_path):
    pre, post = make_pre_post_processors(config, pretrained_path=str(legacy))
    assert type(pre.steps[3]) is NormalizerProcessorStep
    assert torch.equal(
        post(_batch()["action"]), _batch()["action"] * STATS["action"]["std"] + STATS["action"]["mean"]
    )
    check_saved_processors(legacy, config)
    broken = tmp_path / "broken"
    shutil.copytree(legacy, broken)
    state = load_file(broken / LEGACY_STATE)
    save_file(state | {"observation.state.std": torch.zeros(8)}, str(broken / LEGACY_STATE))
    with pytest.raises(ValueError, match=f"{LEGACY_STATE}: stats for 'observation.state' have zero spread"):
        check_saved_processors(broken, config)


# --- checkpoints saved while the checked steps kept the stats in the pipeline JSON ------------------------
@pytest.fixture(scope="module")
def json_stats(saved, tmp_path_factory):
    """`saved` as the checked steps wrote it before the stats moved to the state file: in each JSON step."""
    path = tmp_path_factory.mktemp("json_stats")
    for file in (PRE, POST):
        spec = json.loads((saved / file).read_text())
        step = next(s for s in spec["steps"] if "state_file" in s)
        step["config"]["stats"] = _read_stats(saved / step.pop("state_file"))
        (path / file).write_text(json.dumps(spec))
    return path


def test_a_json_stats_checkpoint_still_loads_and_is_checked(config, saved, json_stats, tmp_path):
    (pre, post), (ref_pre, ref_post) = (
        make_pre_post_processors(config, pretrained_path=str(p)) for p in (json_stats, saved)
    )
    assert torch.equal(pre(_batch())["observation.state"], ref_pre(_batch())["observation.state"])
    assert torch.equal(post(_batch()["action"]), ref_post(_batch()["action"]))
    check_saved_processors(json_stats, config)
    broken = tmp_path / "broken"
    shutil.copytree(json_stats, broken)
    spec = json.loads((broken / PRE).read_text())
    spec["steps"][3]["config"]["stats"]["observation.state"]["std"] = [0.0] * 8
    (broken / PRE).write_text(json.dumps(spec))
    with pytest.raises(ValueError, match=f"{PRE}: stats for 'observation.state' have zero spread"):
        check_saved_processors(broken, config)
    with pytest.raises(ValueError, match="zero spread"):  # LeRobot's wrapper of the constructor's error
        make_pre_post_processors(config, pretrained_path=str(broken))
