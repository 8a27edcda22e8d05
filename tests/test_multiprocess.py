"""Two-process training with the real `lerobot-train` on CPU (gloo): both ranks must end with the same model.

Each run launches tests/ddp_train_probe.py (LeRobot's train main, in-process, plus a dump of each rank's
state dict) under torchrun / accelerate launch. The negative control switches DDP's gradient all-reduce
off: the ranks then see different samples and different (rank-seeded) noise, so their parameters must
differ — which shows the equality check can fail and that the equality comes from gradient sync, not
from both ranks happening to do the same thing.
"""

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest
import torch
from conftest import BIN, tiny_policy_flags
from safetensors.torch import load_file

PROBE = Path(__file__).with_name("ddp_train_probe.py")
STEPS, BATCH = 3, 2
TIMEOUT_S = 240


def launch(launcher: str, dataset: Path, vlm: Path, out: Path, *probe_flags: str) -> str:
    if launcher == "torchrun":
        cmd = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2"]
    else:  # what LeRobot documents for multi-GPU; on a CPU-only machine it runs the same gloo processes
        cmd = [
            str(BIN / "accelerate"),
            "launch",
            "--multi_gpu",
            "--num_processes=2",
            "--num_machines=1",
            "--mixed_precision=no",
            "--dynamo_backend=no",
            "--main_process_port=0",
        ]
    cmd += [
        str(PROBE),
        f"--probe_out={out / 'dump'}",
        *probe_flags,
        "--policy.type=simvla",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        *tiny_policy_flags(vlm),
        f"--steps={STEPS}",
        f"--batch_size={BATCH}",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out / 'run'}",
        "--log_freq=1",
        "--save_checkpoint=false",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    # Own process group: on a timeout the launcher *and* its worker ranks are killed, no orphans left.
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
    )
    try:
        log, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        raise AssertionError(f"{launcher} did not finish in {TIMEOUT_S} s:\n{log[-6000:]}") from None
    assert proc.returncode == 0, f"{launcher} failed ({proc.returncode}):\n{log[-6000:]}"
    return log


def load_ranks(out: Path):
    dump = out / "dump"
    metas = [json.loads((dump / f"rank{r}.json").read_text()) for r in (0, 1)]
    states = [load_file(str(dump / f"rank{r}.safetensors")) for r in (0, 1)]
    return metas, states


def differing(states) -> list[str]:
    a, b = states
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


@pytest.mark.parametrize("launcher", ["torchrun", "accelerate"])
def test_two_ranks_train_the_same_model(launcher, tiny_dataset, tiny_smolvlm, tmp_path):
    log = launch(launcher, tiny_dataset, tiny_smolvlm, tmp_path)
    assert f"effective batch size: {2 * BATCH}" in log
    metas, states = load_ranks(tmp_path)
    assert [m["rank"] for m in metas] == [0, 1] and all(m["world_size"] == 2 for m in metas)
    assert all(m["backend"] == "gloo" and m["training_forward_passes"] == STEPS for m in metas)
    # Each rank saw its own shard of every global batch: BATCH samples per step, none shared.
    for step0, step1 in zip(metas[0]["indices"], metas[1]["indices"], strict=True):
        assert len(step0) == len(step1) == BATCH and not set(step0) & set(step1)
    assert len(metas[0]["indices"]) == STEPS
    assert differing(states) == []


def test_without_gradient_sync_the_ranks_diverge(tiny_dataset, tiny_smolvlm, tmp_path):
    launch("torchrun", tiny_dataset, tiny_smolvlm, tmp_path, "--probe_no_grad_sync")
    metas, states = load_ranks(tmp_path)
    assert all(m["ddp_sync_disabled"] for m in metas)
    diff = differing(states)
    trainable = [k for k in states[0] if k != "training_forward_passes"]
    assert len(diff) > 0.9 * len(trainable), f"only {len(diff)}/{len(trainable)} tensors differ"
