"""Two-process training with the real `lerobot-train` on CPU (gloo): both ranks must end with the same model.

Each run launches tests/ddp_train_probe.py (LeRobot's train main, in-process, plus a dump of each rank's
state dict) under torchrun / accelerate launch. The negative control switches DDP's gradient all-reduce
off: the ranks then see different samples and different (rank-seeded) noise, so their parameters must
differ — which shows the equality check can fail and that the equality comes from gradient sync, not
from both ranks happening to do the same thing. The freeze-schedule tests run `--policy.vlm_freeze_steps`
through its window and past it under torchrun (the probe's `--probe_dump_before` records the weights
between steps); their negative control is the same run without the window.
"""

import json
from pathlib import Path

import pytest
import torch
from conftest import BIN, run_ranks, tiny_flags_of, tiny_policy_flags
from safetensors.torch import load_file

PROBE = Path(__file__).with_name("ddp_train_probe.py")
STEPS, BATCH = 3, 2
TIMEOUT_S = 240


def launch(
    launcher: str, dataset: Path, vlm: Path, out: Path, *probe_flags: str, steps: int = STEPS, policy=None
) -> str:
    """The tiny SimVLA on backbone `vlm`, or the policy of the flags `policy` (its --policy.type included)."""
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
        *(policy or ["--policy.type=simvla", *tiny_policy_flags(vlm)]),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        f"--steps={steps}",
        f"--batch_size={BATCH}",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out / 'run'}",
        "--log_freq=1",
        "--save_checkpoint=false",
        *probe_flags,  # the probe's own flags and any further lerobot-train flags
    ]
    return run_ranks(cmd, TIMEOUT_S)


def load_ranks(out: Path):
    dump = out / "dump"
    metas = [json.loads((dump / f"rank{r}.json").read_text()) for r in (0, 1)]
    states = [load_file(str(dump / f"rank{r}.safetensors")) for r in (0, 1)]
    return metas, states


def differing(states) -> list[str]:
    a, b = states
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


@pytest.mark.parametrize(
    "launcher, policy_type", [("torchrun", "simvla"), ("accelerate", "simvla"), ("torchrun", "simvla2")]
)
def test_two_ranks_train_the_same_model(launcher, policy_type, tiny_dataset, request, tmp_path):
    policy = tiny_flags_of(policy_type, request)
    if policy_type == "simvla2":  # a freeze window over the first step: both ranks freeze and unfreeze alike
        policy += ["--policy.vlm_freeze_steps=1", "--policy.language_dropout=0.5"]
    log = launch(launcher, tiny_dataset, None, tmp_path, policy=policy)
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


FREEZE = 2  # --policy.vlm_freeze_steps: steps 0 and 1 train the action encoder/decoder only, then everything
IN_WINDOW = ("model.head.action_encoder.", "model.head.action_decoder.")


def freeze_run(dataset: Path, vlm: Path, out: Path, freeze_steps: int):
    """torchrun, 2 ranks, 2 × FREEZE steps: the rank-0 weights before step 0, before step FREEZE and at the
    end, the final weights of both ranks and each rank's per-step losses."""
    launch(
        "torchrun",
        dataset,
        vlm,
        out,
        f"--probe_dump_before=0,{FREEZE}",
        f"--policy.vlm_freeze_steps={freeze_steps}",
        steps=2 * FREEZE,
    )
    metas, final = load_ranks(out)
    start, window_end = (load_file(str(out / "dump" / f"rank0_step{k}.safetensors")) for k in (0, FREEZE))
    return [m["losses"] for m in metas], (start, window_end, final[0]), final


def changed(a: dict, b: dict) -> set[str]:
    return {k for k in a if k != "training_forward_passes" and not torch.equal(a[k], b[k])}


@pytest.fixture(scope="module")
def windowed(tiny_dataset, tiny_smolvlm, tmp_path_factory):
    return freeze_run(tiny_dataset, tiny_smolvlm, tmp_path_factory.mktemp("windowed"), FREEZE)


def test_vlm_freeze_window_under_ddp(windowed, tiny_dataset, tiny_smolvlm, tmp_path):
    """The VLM's requires_grad flips after DDP has wrapped the model (find_unused_parameters=True): inside
    the window only the action encoder/decoder move, after it the VLM trains, the ranks stay identical, and
    a second run with the same seeds has the same losses."""
    losses, (start, window_end, end), final = windowed
    vlm = {k for k in start if k.startswith("model.vlm.")}
    in_window = {k for k in start if k.startswith(IN_WINDOW)}
    assert vlm and in_window
    assert changed(start, window_end) == in_window
    assert vlm <= changed(window_end, end), "the VLM did not train after the window"
    assert differing(final) == []
    assert all(len(rank_losses) == 2 * FREEZE for rank_losses in losses)
    again, _, _ = freeze_run(tiny_dataset, tiny_smolvlm, tmp_path, FREEZE)
    assert again == losses


def test_without_the_window_the_vlm_trains_at_once(windowed, tiny_dataset, tiny_smolvlm, tmp_path):
    """Negative control of the test above: vlm_freeze_steps=0 moves the VLM in the first steps, and the
    losses part from the windowed run's after its first step (same weights, batch and noise at step 0)."""
    losses, (start, window_end, _), _ = freeze_run(tiny_dataset, tiny_smolvlm, tmp_path, 0)
    vlm = {k for k in start if k.startswith("model.vlm.")}
    assert vlm <= changed(start, window_end)
    for rank_losses, rank_windowed in zip(losses, windowed[0], strict=True):
        assert rank_losses[0] == rank_windowed[0]
        assert all(a != b for a, b in zip(rank_losses[1:], rank_windowed[1:], strict=True))
