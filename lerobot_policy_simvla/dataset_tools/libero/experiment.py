"""The steps the offline LIBERO experiments share (`examples/libero_quickstart.py`,
`benchmarks/learning.py`): run a LeRobot CLI with its log, the command lines that record scripted demos,
train and evaluate in LIBERO, the quick-start's small SimVLA, and the untrained copy of a checkpoint.

Every step runs the real CLI in its own process, so the simulator's threads end with it.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

BIN = Path(sys.executable).parent
SUITE = "libero_spatial"


def run_cli(
    cmd: list[str], log: Path, prefix: str = "", env: dict[str, str] | None = None, append: bool = False
) -> None:
    """Run a command, keep its full log (`append`: after what the log holds) and stream its progress lines
    (training steps, success rates, recorded demos); exits with the log's tail when it fails."""
    print(f"{prefix}$ {' '.join(cmd)}", flush=True)
    with open(log, "a" if append else "w") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        for line in proc.stdout:
            f.write(line)
            if "step:" in line or "pc_success" in line or line.startswith("[record]"):
                print(f"{prefix}  {line.rstrip()[-160:]}", flush=True)
    if proc.wait():
        tail = "".join(log.read_text().splitlines(keepends=True)[-30:])
        sys.exit(f"{tail}\n{cmd[0]} failed (exit {proc.returncode}); full log: {log}")


def record_command(
    root: Path,
    episodes: int,
    tasks: list[int],
    image: int,
    first_init_state: int,
    report: Path,
    max_steps: int | None = None,
) -> list[str]:
    """Scripted demos of `tasks`, `episodes` each, from init states `first_init_state` on (lerobot-eval's
    episode i starts from init state i, so first_init_state ≥ the eval episodes keeps the eval unseen)."""
    return [
        sys.executable,
        "-m",
        "lerobot_policy_simvla.dataset_tools.libero.record",
        f"--root={root}",
        f"--episodes={episodes}",
        f"--tasks={','.join(map(str, tasks))}",
        f"--height={image}",
        f"--width={image}",
        "--images",  # PNG frames: far cheaper to read at random during training than video on a CPU
        f"--max-failures={episodes}",
        f"--first-init-state={first_init_state}",
        f"--report={report}",
        *([f"--max-steps={max_steps}"] if max_steps else []),
    ]


def train_command(
    policy_flags: list[str],
    repo_id: str,
    dataset: Path,
    steps: int,
    batch_size: int,
    out: Path,
    overrides: Sequence[str] = (),
) -> list[str]:
    """lerobot-train on a local dataset, on the CPU, saving once at the end. `policy_flags` pick the policy;
    `overrides` come last, so they win over every flag here."""
    return [
        str(BIN / "lerobot-train"),
        *policy_flags,
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset}",
        "--dataset.video_backend=pyav",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, min(100, steps // 2))}",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
        *overrides,
    ]


def eval_command(
    checkpoint: Path,
    tasks: list[int],
    image: int,
    episodes: int,
    episode_length: int,
    out: Path,
    overrides: Sequence[str] = (),
) -> list[str]:
    """lerobot-eval on LIBERO: `episodes` per task; the fixed seed gives every policy the same episodes.
    `overrides` (`--policy.*` flags) come last and change the loaded config."""
    return [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=libero",
        f"--env.task={SUITE}",
        f"--env.task_ids=[{','.join(map(str, tasks))}]",
        f"--env.observation_height={image}",
        f"--env.observation_width={image}",
        f"--env.episode_length={episode_length}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--seed=1000",
        f"--output_dir={out}",
        *overrides,
    ]


def small_simvla_flags(vlm: str, load_vlm_weights: bool = False, tokenizer: str | None = None) -> list[str]:
    """The quick-start's SimVLA: a small head, small images and a higher LR, so that it trains on a CPU in
    minutes. With `tokenizer`, SimVLA 2.0 (`vlm` is then its SigLIP tower) on the same head, LR and schedule
    (SimVLA's: no freeze window, no warm-up), so that the two differ in the encoder alone."""
    kind = ["--policy.type=simvla"]
    if tokenizer is not None:
        kind = ["--policy.type=simvla2", f"--policy.tokenizer_name={tokenizer}"]
        kind += ["--policy.vlm_freeze_steps=0", "--policy.scheduler_warmup_steps=0"]
    return [
        *kind,
        f"--policy.vlm_model_name={vlm}",
        f"--policy.load_vlm_weights={str(load_vlm_weights).lower()}",
        *([] if load_vlm_weights else ["--policy.image_size=64"]),
        "--policy.head_hidden_size=256",
        "--policy.head_depth=4",
        "--policy.head_num_heads=4",
        "--policy.optimizer_lr=1e-3",
    ]


def untrained_copy(trained: Path, dst: Path) -> Path:
    """The trained checkpoint (config, vlm/, processors with the same stats) with freshly initialised weights:
    the floor that shows what training added. The VLM starts as the config's `vlm_model_name` gives it."""
    import shutil

    import torch
    from lerobot.policies.factory import get_policy_class

    from lerobot_policy_simvla.checkpoint import load_config

    shutil.copytree(trained, dst, dirs_exist_ok=True)
    torch.manual_seed(0)
    config = load_config(trained)
    get_policy_class(config.type)(config).save_pretrained(dst)
    return dst
