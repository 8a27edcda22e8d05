"""The real `lerobot-train` CLI on a LeRobot v3 dataset written to disk, offline."""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from conftest import BIN, make_batch, run_cli, tiny_policy_flags, write_dataset
from test_precision import probed_training

from lerobot_policy_simvla import SimVLAPolicy

STEP_LOSS = re.compile(r"step:(\d+) .*?loss:([0-9.]+)")


def train_flags(dataset: Path, vlm: Path, out: Path, steps: int, **extra) -> list[str]:
    flags = [
        "--policy.type=simvla",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        *tiny_policy_flags(vlm),
        f"--steps={steps}",
        "--batch_size=4",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
        "--log_freq=1",
    ]
    return flags + [f"--{k}={v}" for k, v in extra.items()]


def losses(log: str) -> dict[int, str]:
    return {int(s): loss for s, loss in STEP_LOSS.findall(log)}


def test_train_checkpoint_load_and_identical_actions(tiny_dataset, tiny_smolvlm, tmp_path):
    proc = run_cli(
        "lerobot-train", *train_flags(tiny_dataset, tiny_smolvlm, tmp_path / "run", 4, save_freq=4)
    )
    assert len(losses(proc.stdout + proc.stderr)) == 4
    ckpt = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    for name in [
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "vlm/config.json",
        "vlm/tokenizer.json",
    ]:
        assert (ckpt / name).is_file(), name
    a, b = SimVLAPolicy.from_pretrained(ckpt), SimVLAPolicy.from_pretrained(ckpt)
    assert int(a.training_forward_passes) == 4
    batch = make_batch()
    torch.manual_seed(0)
    act_a = a.select_action(batch)
    torch.manual_seed(0)
    act_b = b.select_action(batch)
    assert torch.equal(act_a, act_b)


def test_killed_run_resumes_on_the_same_loss_trajectory(tiny_dataset, tiny_smolvlm, tmp_path):
    """Also runs the fused AdamW preset: its optimizer type must parse back from train_config.json on
    resume."""
    steps = 60
    fused = {"policy.optimizer_fused": "true"}
    full = run_cli(
        "lerobot-train",
        *train_flags(tiny_dataset, tiny_smolvlm, tmp_path / "full", steps, save_freq=5, **fused),
    )
    reference = losses(full.stdout + full.stderr)
    assert len(reference) == steps

    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            str(BIN / "lerobot-train"),
            *train_flags(tiny_dataset, tiny_smolvlm, out, steps, save_freq=5, **fused),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    last = out / "checkpoints" / "last"
    deadline = time.time() + 600
    while not last.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = int(last.resolve().name)
    train_config = json.loads((last / "pretrained_model" / "train_config.json").read_text())
    assert train_config["optimizer"]["type"] == "simvla_adamw_fused"
    assert killed_at < steps, "the run finished before it could be killed"
    resumed = run_cli(
        "lerobot-train", f"--config_path={last}/pretrained_model/train_config.json", "--resume=true"
    )
    after = losses(resumed.stdout + resumed.stderr)
    assert min(after) == killed_at + 1 and max(after) == steps
    assert after == {s: reference[s] for s in after}  # same data order, noise, t and dropout per step


def test_each_seed_draws_its_own_training_noise(tiny_dataset, tiny_smolvlm, tmp_path):
    """lerobot-train seeds torch with --seed before it builds the policy; with the default train_seed=None
    the training stream follows that seed: --seed=1 twice draws the same noise, flow time and dropout per
    pass, --seed=2 others. The run's seed is recorded in its train_config.json, and config.json keeps
    train_seed=None, so a resume (which seeds torch again with the recorded seed) continues the stream and a
    fine-tune from the checkpoint, a new run, follows its own --seed. The precision probe reads the RNG state
    each training loss starts from."""

    def run(name: str, seed: int) -> tuple[list[str], int, int | None]:
        (tmp_path / name).mkdir()
        probed_training(tmp_path / name, tiny_dataset, tiny_smolvlm, f"--seed={seed}")
        streams = [json.loads(line)["rng"] for line in (tmp_path / name / "precision.jsonl").open()]
        ckpt = tmp_path / name / "run" / "checkpoints" / "last" / "pretrained_model"
        recorded = json.loads((ckpt / "train_config.json").read_text())["seed"]
        return streams, recorded, json.loads((ckpt / "config.json").read_text())["train_seed"]

    one, again, two = run("one", 1), run("again", 1), run("two", 2)
    assert len(set(one[0])) == 2, one[0]  # each pass its own stream
    assert one[0] == again[0], "the same --seed must draw the same training noise"
    assert not set(one[0]) & set(two[0]), f"--seed=1 and --seed=2 drew the same training noise: {one[0]}"
    assert (one[1], again[1], two[1]) == (1, 1, 2)  # the seed each run used, in its train_config.json
    assert one[2] is None and two[2] is None, "config.json must keep train_seed=None"


def test_overfits_a_handful_of_frames(tiny_smolvlm, tmp_path):
    dataset = write_dataset(tmp_path / "few", episodes=1, length=8)
    flags = train_flags(
        dataset, tiny_smolvlm, tmp_path / "run", 400, save_checkpoint="false", log_freq=50, batch_size=8
    )
    flags = [f for f in flags if f not in ("--policy.head_hidden_size=32", "--batch_size=4", "--log_freq=1")]
    flags += ["--policy.head_hidden_size=64", "--policy.head_dropout=0", "--policy.optimizer_lr=1e-3"]
    proc = run_cli("lerobot-train", *flags)
    curve = {s: float(v) for s, v in losses(proc.stdout + proc.stderr).items()}
    print("loss curve", curve, file=sys.stderr)
    assert curve[400] < curve[50] / 5, curve
