"""The real `lerobot-train` CLI on a LeRobot v3 dataset written to disk, offline."""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from conftest import BIN, make_batch, run_cli, tiny_policy_flags, tiny_simvla2_flags, write_dataset
from test_precision import probed_training

from lerobot_policy_simvla import SimVLAPolicy

STEP_LOSS = re.compile(r"step:(\d+) .*?loss:([0-9.]+)")


def train_flags(dataset: Path, vlm: Path, out: Path | None, steps: int, policy=None, **extra) -> list[str]:
    """The tiny SimVLA on backbone `vlm`, or the policy of the flags `policy` (its --policy.type included), on
    `dataset`; out=None: no --output_dir (the caller adds it)."""
    flags = [
        *(policy or ["--policy.type=simvla", *tiny_policy_flags(vlm)]),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        f"--steps={steps}",
        "--batch_size=4",
        "--num_workers=0",
        "--wandb.enable=false",
        *([f"--output_dir={out}"] if out else []),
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


def killed_and_resumed(flags: list[str], out: Path, steps: int) -> tuple[dict, dict, int, dict]:
    """`lerobot-train flags` run whole, then again killed at its first checkpoint and resumed with
    --resume=true: (the whole run's losses, the resumed run's, the step it was killed at, the
    train_config.json the resume read)."""
    full = run_cli("lerobot-train", *flags, f"--output_dir={out / 'full'}")
    reference = losses(full.stdout + full.stderr)
    assert len(reference) == steps
    killed = out / "killed"
    proc = subprocess.Popen(
        [str(BIN / "lerobot-train"), *flags, f"--output_dir={killed}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    last = killed / "checkpoints" / "last"
    deadline = time.time() + 600
    while not last.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = int(last.resolve().name)
    assert killed_at < steps, "the run finished before it could be killed"
    train_config = json.loads((last / "pretrained_model" / "train_config.json").read_text())
    resumed = run_cli(
        "lerobot-train", f"--config_path={last}/pretrained_model/train_config.json", "--resume=true"
    )
    after = losses(resumed.stdout + resumed.stderr)
    assert min(after) == killed_at + 1 and max(after) == steps
    return reference, after, killed_at, train_config


def test_killed_run_resumes_on_the_same_loss_trajectory(tiny_dataset, tiny_smolvlm, tmp_path):
    """Also runs the fused AdamW preset: its optimizer type must parse back from train_config.json on
    resume."""
    flags = train_flags(
        tiny_dataset, tiny_smolvlm, None, 60, save_freq=5, **{"policy.optimizer_fused": "true"}
    )
    reference, after, _, train_config = killed_and_resumed(flags, tmp_path, 60)
    assert after == {s: reference[s] for s in after}  # same data order, noise, t and dropout per step
    assert train_config["optimizer"]["type"] == "simvla_adamw_fused"


def test_a_simvla2_run_resumes_exactly_across_its_freeze_window(
    tiny_dataset, tiny_siglip, tiny_wordpiece, tmp_path
):
    """SimVLA 2.0's recipe parts that a resume must carry: the VLM freeze window (here 8 passes, so the run is
    killed inside it and resumes across its end), language dropout drawn per sample, the LR groups (vision,
    text embedding, head) and the warm-up scheduler. The resumed losses are the whole run's, step for step."""
    simvla2 = tiny_simvla2_flags(tiny_siglip, tiny_wordpiece)
    extra = {"save_freq": 5, "policy.vlm_freeze_steps": 8, "policy.language_dropout": 0.5}
    flags = train_flags(tiny_dataset, None, None, 16, policy=simvla2, **extra)
    reference, after, killed_at, _ = killed_and_resumed(flags, tmp_path, 16)
    assert killed_at < 8, killed_at  # killed inside the freeze window
    assert after == {s: reference[s] for s in after}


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
