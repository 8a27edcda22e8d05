"""The compute precision chosen from the hardware (precision.py, docs/precision.md): the rule as a pure
function, a policy's training step, and the autocast that really runs in a 2-step lerobot-train (on each
LeRobot: .ci/run runs this file under LeRobot main too)."""

import json
import logging
import os
from pathlib import Path

import pytest
import torch
from conftest import make_batch, make_config, run_cli, tiny_policy_flags
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_policy_simvla import SimVLAPolicy, precision
from lerobot_policy_simvla.checkpoint import load_config
from lerobot_policy_simvla.precision import Hardware, choose_precision, probe_hardware

BF16, FP32 = torch.bfloat16, torch.float32
ON_MAIN = hasattr(PreTrainedPolicy, "drop_queued_actions")
H100 = Hardware("cuda", "NVIDIA H100", cuda_capability=(9, 0))
A100 = Hardware("cuda", "NVIDIA A100", cuda_capability=(8, 0))
T4 = Hardware("cuda", "Tesla T4", cuda_capability=(7, 5))
V100 = Hardware("cuda", "Tesla V100", cuda_capability=(7, 0))
XEON_AMX = Hardware("cpu", "Xeon", cpu_isa="AVX512", cpu_amx=True, cpu_avx512_bf16=True)
COOPER_LAKE = Hardware("cpu", "Xeon", cpu_isa="AVX512", cpu_avx512_bf16=True)
SKYLAKE = Hardware("cpu", "Xeon", cpu_isa="AVX512")  # AVX-512 without bf16 units: oneDNN emulates
EPYC_AVX2 = Hardware("cpu", "AMD EPYC", cpu_isa="AVX2")
MPS = Hardware("mps", "mps")


@pytest.mark.parametrize(
    ("hardware", "auto"),
    [(H100, BF16), (A100, BF16), (T4, FP32), (V100, FP32), (XEON_AMX, BF16), (COOPER_LAKE, BF16)]
    + [(SKYLAKE, FP32), (EPYC_AVX2, FP32), (MPS, FP32)],
)
def test_auto_is_bf16_exactly_where_the_device_computes_it_natively(hardware, auto):
    chosen = choose_precision("auto", hardware)
    assert chosen.dtype == auto and chosen.autocast == (BF16 if auto == BF16 else None)
    assert chosen.warning is None
    assert "policy.dtype=auto" in chosen.log and str(hardware) in chosen.log
    assert ("trains under bfloat16 autocast" if auto == BF16 else "trains in float32") in chosen.log


@pytest.mark.parametrize("hardware", [H100, T4, XEON_AMX, EPYC_AVX2, MPS])
def test_an_explicit_dtype_is_honoured_and_explicit_bf16_off_native_warns(hardware):
    native = hardware.native_bf16()[0]
    bf16 = choose_precision("bfloat16", hardware)
    assert bf16.dtype == bf16.autocast == BF16 and "as asked" in bf16.log
    assert (bf16.warning is None) is native
    if not native:
        assert "slow path" in bf16.warning and "--policy.dtype=auto" in bf16.warning
    fp32 = choose_precision("float32", hardware)
    assert fp32.dtype == FP32 and fp32.autocast is None and fp32.warning is None


@pytest.mark.parametrize("requested", ["auto", "bfloat16", "float32"])
@pytest.mark.parametrize("outer", [BF16, torch.float16])
def test_an_autocast_opened_outside_the_policy_wins_and_the_line_says_so(requested, outer):
    chosen = choose_precision(requested, EPYC_AVX2, outer=outer)
    assert chosen.dtype == outer and chosen.autocast is None  # the policy opens none of its own
    assert f"the {str(outer).removeprefix('torch.')} autocast opened outside the policy" in chosen.log


def test_the_capabilities_named_in_the_line_are_the_ones_that_decided():
    assert "compute capability 7.5 < 8.0" in choose_precision("auto", T4).log
    assert "AMX" in choose_precision("auto", XEON_AMX).log
    assert "AVX512 without AMX or AVX512-BF16" in choose_precision("auto", SKYLAKE).log
    assert "bf16 on mps is not verified" in choose_precision("auto", MPS).log


def linear_output_dtypes(policy: SimVLAPolicy, batch: dict) -> set[torch.dtype]:
    dtypes, hooks = set(), []
    for module in policy.modules():
        if isinstance(module, torch.nn.Linear):
            hooks.append(module.register_forward_hook(lambda m, i, out: dtypes.add(out.dtype)))
    try:
        loss, _ = policy.forward(batch)
    finally:
        for h in hooks:
            h.remove()
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    return dtypes


def test_a_default_training_step_computes_in_what_the_rule_gives_for_this_machine(tiny_smolvlm, caplog):
    this_machine = choose_precision("auto", probe_hardware("cpu"))
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).train()  # dtype: the default
    assert policy.config.dtype == "auto"
    with caplog.at_level(logging.INFO, logger=precision.__name__):
        assert linear_output_dtypes(policy, make_batch()) == {this_machine.dtype}
        linear_output_dtypes(policy, make_batch())
    lines = [r.getMessage() for r in caplog.records if r.name == precision.__name__]
    assert lines == [this_machine.log]  # one line, once, naming the device and its capability


def test_explicit_bf16_still_autocasts_and_warns_once_off_native(tiny_smolvlm, caplog):
    native = probe_hardware("cpu").native_bf16()[0]
    policy = SimVLAPolicy(make_config(tiny_smolvlm, dtype="bfloat16")).train()
    with caplog.at_level(logging.INFO, logger=precision.__name__):
        assert linear_output_dtypes(policy, make_batch()) == {BF16}
        linear_output_dtypes(policy, make_batch())
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and "slow path" in r.getMessage()]
    assert len(warnings) == (0 if native else 1)


def test_explicit_fp32_trains_in_fp32_and_an_outer_autocast_is_honoured(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, dtype="float32")).train()
    assert linear_output_dtypes(policy, make_batch()) == {FP32}
    with torch.autocast("cpu", dtype=BF16):  # accelerate's, on LeRobot 0.6.1 or with the flag
        assert linear_output_dtypes(policy, make_batch()) == {BF16}


def test_the_saved_config_keeps_what_was_asked(tiny_smolvlm, tmp_path):
    for asked in ["auto", "bfloat16", "float32"]:
        SimVLAPolicy(make_config(tiny_smolvlm, dtype=asked)).save_pretrained(tmp_path / asked)
        assert json.loads((tmp_path / asked / "config.json").read_text())["dtype"] == asked
        assert load_config(tmp_path / asked).dtype == asked


def test_inference_bf16_casts_the_weights_only_where_bf16_is_native(tiny_smolvlm, monkeypatch, caplog):
    with caplog.at_level(logging.INFO):
        policy = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=True))
    native = probe_hardware("cpu").native_bf16()[0]
    assert {p.dtype for p in policy.parameters()} == {BF16 if native else FP32}
    assert policy.inference_only is native
    if not native:
        assert any("the weights stay float32" in r.getMessage() for r in caplog.records)
    monkeypatch.setattr("lerobot_policy_simvla.modeling_simvla.probe_hardware", lambda device: XEON_AMX)
    cast = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=True))
    assert {p.dtype for p in cast.parameters()} == {BF16} and cast.inference_only


# --- the real lerobot-train: the autocast that runs is the one the rule chose ----------------------------
PROBE_PATH = str(Path(__file__).parent / "plugins")


def probed_training(tmp_path: Path, dataset: Path, vlm: Path, *flags: str, env=None) -> tuple[set, str]:
    """2 real lerobot-train steps with the precision probe; the Linear output dtypes of every training loss
    and the log."""
    record = tmp_path / "precision.jsonl"
    policy_flags = [f for f in tiny_policy_flags(vlm) if not f.startswith("--policy.dtype")]
    env = {
        "PYTHONPATH": os.pathsep.join([PROBE_PATH, os.environ.get("PYTHONPATH", "")]),
        "SIMVLA_PRECISION_PROBE": str(record),
        **(env or {}),
    }
    proc = run_cli(
        "lerobot-train",
        "--policy.type=simvla",
        "--policy.discover_packages_path=simvla_precision_probe",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        *policy_flags,
        *flags,
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={tmp_path / 'run'}",
        env=env,
    )
    lines = [json.loads(line) for line in record.read_text().splitlines()]
    assert len(lines) == 2, lines  # one per training step
    return {d for line in lines for d in line["linear_outputs"]}, proc.stdout + proc.stderr


def test_lerobot_train_by_default_runs_the_autocast_the_rule_chose(tiny_dataset, tiny_smolvlm, tmp_path):
    rule = choose_precision("auto", probe_hardware("cpu"))
    dtypes, log = probed_training(tmp_path, tiny_dataset, tiny_smolvlm)
    assert dtypes == {str(rule.dtype)}, log[-3000:]
    assert rule.log in log  # the one INFO line
    saved = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    assert json.loads(saved.read_text())["dtype"] == "auto"  # the next machine chooses again


def test_lerobot_train_with_explicit_bf16_trains_in_bf16(tiny_dataset, tiny_smolvlm, tmp_path):
    """0.6.1: accelerate's bf16 autocast (from policy.dtype), honoured; main: the policy's own."""
    dtypes, log = probed_training(tmp_path, tiny_dataset, tiny_smolvlm, "--policy.dtype=bfloat16")
    assert dtypes == {"torch.bfloat16"}, log[-3000:]
    assert ("bfloat16 autocast (policy.dtype=bfloat16" if ON_MAIN else "opened outside the policy") in log
    assert ("slow path" in log) is not probe_hardware("cpu").native_bf16()[0]


def test_lerobot_train_honours_the_users_accelerate_bf16_with_auto(tiny_dataset, tiny_smolvlm, tmp_path):
    """The user's mixed precision: main's --accelerator.mixed_precision; on 0.6.1, dtype=auto reaches
    accelerate as None, which then reads ACCELERATE_MIXED_PRECISION (what `accelerate launch
    --mixed_precision bf16` sets)."""
    if ON_MAIN:
        dtypes, log = probed_training(
            tmp_path, tiny_dataset, tiny_smolvlm, "--accelerator.mixed_precision=bf16"
        )
    else:
        env = {"ACCELERATE_MIXED_PRECISION": "bf16"}
        dtypes, log = probed_training(tmp_path, tiny_dataset, tiny_smolvlm, env=env)
    assert dtypes == {"torch.bfloat16"}, log[-3000:]
    assert "bfloat16 autocast opened outside the policy (honoured" in log
