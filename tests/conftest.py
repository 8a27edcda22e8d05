"""Shared fixtures: tiny VLMs of the real architectures and small LeRobot datasets, all built offline."""

import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def fresh_torch_compile():
    """Each test compiles from scratch: dynamo's recompile limit (8 per code object) counts across the tests
    of one process, and many tests build policies that compile the same `SimVLA.sample_actions`."""
    torch.compiler.reset()


def cpu_kind() -> str:
    """The CPU's vendor, torch's kernel level (AVX2, AVX512, ...) and its bf16 units (AMX, AVX512BF16): float
    results are bit-reproducible on one kind of CPU and differ in the last bits between kinds, whose kernels
    round differently (oneDNN takes other paths with AMX or AVX512-BF16)."""
    from lerobot_policy_simvla.precision import probe_hardware

    try:
        with open("/proc/cpuinfo") as info:
            vendor = next(line.split(":")[1].strip() for line in info if line.startswith("vendor_id"))
    except (OSError, StopIteration):
        vendor = platform.processor() or platform.machine()
    cpu = probe_hardware("cpu")
    units = "-AMX" if cpu.cpu_amx else "-AVX512BF16" if cpu.cpu_avx512_bf16 else ""
    return f"{vendor}-{cpu.cpu_isa}{units}"


def pin_for_this_cpu(file: Path) -> Path:
    """`file`'s pin for this kind of CPU (`name.<cpu kind>.safetensors` beside it) where one was made, else
    `file`, the reference pin, checked within float rounding here."""
    own = file.with_name(f"{file.stem}.{cpu_kind()}{file.suffix}")
    return own if own.exists() else file


def assert_pinned(actual: torch.Tensor, file: Path, key: str) -> None:
    """`actual` equals tensor `key` of the pinned safetensors `file` bit for bit on the kind of CPU the pin
    was made on (its metadata "cpu"), and within float rounding (1e-5) on any other kind."""
    from safetensors import safe_open

    with safe_open(file, "pt") as f:
        pinned, pinned_on = f.get_tensor(key), (f.metadata() or {}).get("cpu")
    if pinned_on == cpu_kind():
        assert torch.equal(actual, pinned), f"{key} differs from its pin {file.name}"
    else:  # pinned elsewhere: a code change that moves the numbers by more than rounding still fails
        diff = (actual - pinned).abs().max().item()
        assert diff <= 1e-5, f"{key} differs from {file.name} (pinned on {pinned_on}) by {diff}"


@pytest.fixture
def bf16_native(monkeypatch):
    """For the tests of the bf16 inference path on any CPU: the policy's hardware probe reports AMX, so
    `inference_bf16` casts the weights (precision.py), which a CPU without bf16 units then runs emulated:
    slow at real size, a few seconds at the tests' size."""
    from lerobot_policy_simvla import modeling_simvla
    from lerobot_policy_simvla.precision import Hardware

    amx = Hardware("cpu", "a CPU with AMX, as the test says", cpu_isa="AVX512", cpu_amx=True)
    monkeypatch.setattr(modeling_simvla, "probe_hardware", lambda device: amx)


@pytest.fixture(scope="session")
def tiny_smolvlm(tmp_path_factory) -> Path:
    from lerobot_policy_simvla.tools.offline_vlm import build_tiny_smolvlm

    return build_tiny_smolvlm(tmp_path_factory.mktemp("tiny_smolvlm"))


@pytest.fixture(scope="session")
def tiny_florence2(tmp_path_factory) -> Path:
    from lerobot_policy_simvla.tools.offline_vlm import build_tiny_florence2

    return build_tiny_florence2(tmp_path_factory.mktemp("tiny_florence2"))


@pytest.fixture(scope="session")
def tiny_siglip(tmp_path_factory) -> Path:
    """A full SigLIP (text and vision towers) of the real classes at tiny width: SimVLA 2.0's tower source."""
    from lerobot_policy_simvla.tools.offline_vlm import build_tiny_siglip

    return build_tiny_siglip(tmp_path_factory.mktemp("tiny_siglip"))


@pytest.fixture(scope="session")
def tiny_wordpiece(tmp_path_factory) -> Path:
    """An uncased BERT WordPiece tokenizer over a small vocabulary: SimVLA 2.0's tokenizer source."""
    from lerobot_policy_simvla.tools.offline_vlm import build_wordpiece_tokenizer

    return build_wordpiece_tokenizer(tmp_path_factory.mktemp("tiny_wordpiece"))


def tiny_simvla2_flags(siglip_dir: Path, tokenizer_dir: Path) -> list[str]:
    """`--policy.type=simvla2` at the tiny size: SigLIP tower and WordPiece tokenizer built offline."""
    return [
        "--policy.type=simvla2",
        *tiny_policy_flags(siglip_dir),
        f"--policy.tokenizer_name={tokenizer_dir}",
    ]


def make_simvla2_config(siglip_dir: Path, tokenizer_dir: Path, **overrides):
    """make_config's tiny model as a SimVLA 2.0 (SigLIP tower, WordPiece tokenizer)."""
    from lerobot_policy_simvla import SimVLA2Config

    return make_config(siglip_dir, config_class=SimVLA2Config, tokenizer_name=str(tokenizer_dir), **overrides)


def tiny_policy_of(policy_type: str, request, **overrides):
    """make_config's tiny model as a policy of `policy_type` ("simvla": SmolVLM; "simvla2": SigLIP and
    WordPiece), its backbones from the session fixtures (`request`): one test body for both types."""
    from lerobot_policy_simvla import SimVLA2Policy, SimVLAPolicy

    if policy_type == "simvla":
        return SimVLAPolicy(make_config(request.getfixturevalue("tiny_smolvlm"), **overrides))
    tiny = [request.getfixturevalue(name) for name in ("tiny_siglip", "tiny_wordpiece")]
    return SimVLA2Policy(make_simvla2_config(*tiny, **overrides))


def tiny_flags_of(policy_type: str, request) -> list[str]:
    """tiny_policy_of's policy as lerobot-train flags, `--policy.type` included."""
    if policy_type == "simvla":
        return ["--policy.type=simvla", *tiny_policy_flags(request.getfixturevalue("tiny_smolvlm"))]
    return tiny_simvla2_flags(*(request.getfixturevalue(name) for name in ("tiny_siglip", "tiny_wordpiece")))


def write_dataset(
    root: Path,
    repo_id: str = "local/tiny",
    episodes: int = 2,
    length: int = 20,
    size: int = 32,
    seed: int = 0,
) -> Path:
    """LIBERO-shaped dataset (2 cameras, 8-d state, 7-d action) whose actions depend on the state,
    so a policy can learn it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    img = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channel"]}
    features = {
        "observation.images.image": img,
        "observation.images.image2": dict(img),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        task = ["pick up the black bowl", "put the bowl on the plate"][ep % 2]
        for t in range(length):
            state = rng.normal(size=8).astype(np.float32)
            ds.add_frame(
                {
                    "observation.images.image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                    "observation.images.image2": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                    "observation.state": state,
                    "action": np.tanh(state[:7] + 0.1 * t).astype(np.float32),
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("datasets") / "tiny")


def tiny_head(conditioning="concat", **overrides):
    """A seeded tiny action head (context width 24) in eval mode, for head-level tests."""
    from lerobot_policy_simvla.action_head import ActionHead

    torch.manual_seed(0)
    kwargs = dict(
        action_dim=7, state_dim=8, context_dim=24, chunk_size=10, hidden_size=32, depth=2, num_heads=4
    )
    return ActionHead(**(kwargs | overrides), conditioning=conditioning).eval()


def tiny_policy_flags(vlm_dir: Path) -> list[str]:
    """A SimVLA small enough to train in seconds on CPU, same code paths as the paper model."""
    return [
        f"--policy.vlm_model_name={vlm_dir}",
        "--policy.load_vlm_weights=false",
        "--policy.image_size=64",
        "--policy.head_hidden_size=32",
        "--policy.head_depth=2",
        "--policy.head_num_heads=4",
        "--policy.device=cpu",
        "--policy.dtype=float32",
        "--policy.push_to_hub=false",
    ]


def run_cli(
    name: str, *args: str, timeout: int = 900, check: bool = True, env=None, cwd=None
) -> subprocess.CompletedProcess:
    """Run a real lerobot console script (lerobot-train, lerobot-eval) from this venv."""
    proc = subprocess.run(
        [str(BIN / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
        cwd=cwd,
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"{name} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def run_ranks(cmd: list[str], timeout: int, **env: str) -> str:
    """A multi-process launcher (torchrun, accelerate launch) in its own process group, so that on a timeout
    the launcher *and* its ranks are killed, no orphans left; returns its output, which a failure shows."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **env}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
    )
    try:
        log, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        raise AssertionError(f"{Path(cmd[0]).name} did not finish in {timeout} s:\n{log[-6000:]}") from None
    assert proc.returncode == 0, f"{Path(cmd[0]).name} failed ({proc.returncode}):\n{log[-6000:]}"
    return log


def render_card(policy, dataset_repo_id: str = "local/tiny", dataset_meta=None, steps: int = 2):
    """The model card LeRobot renders when it publishes `policy`: LeRobot 0.6.1's policy method, or main's
    free function (which the plugin wraps); tags and license come from the policy's config on both."""
    from types import SimpleNamespace

    from lerobot_policy_simvla.compat import CARD_IS_A_POLICY_METHOD

    c = policy.config
    train = SimpleNamespace(
        dataset=SimpleNamespace(repo_id=dataset_repo_id), steps=steps, batch_size=7, seed=3, optimizer=None
    )
    if CARD_IS_A_POLICY_METHOD:
        return policy.generate_model_card(
            dataset_repo_id, "simvla", c.license, c.tags, cfg=train, dataset_meta=dataset_meta
        )
    from lerobot.common.train_utils import generate_model_card

    return generate_model_card(c, cfg=train, dataset_meta=dataset_meta)


def make_config(vlm_dir: Path, config_class=None, **overrides):
    """A tiny two-camera LIBERO-shaped config (`config_class`: SimVLAConfig unless given)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_simvla import SimVLAConfig

    kwargs = dict(
        device="cpu",
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        image_size=64,
        head_hidden_size=32,
        head_depth=2,
        head_num_heads=4,
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    kwargs.update(overrides)
    return (config_class or SimVLAConfig)(**kwargs)


def make_batch(batch_size: int = 2, chunk: int = 10, seed: int = 0, size: int = 32) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.image": torch.rand(batch_size, 3, size, size, generator=g),
        "observation.images.image2": torch.rand(batch_size, 3, size, size, generator=g),
        "observation.state": torch.randn(batch_size, 8, generator=g),
        "task": ["pick up the black bowl", "put it on the plate"][:batch_size] * (batch_size // 2 or 1),
        "action": torch.randn(batch_size, chunk, 7, generator=g),
        "action_is_pad": torch.zeros(batch_size, chunk, dtype=torch.bool),
    }


# the flags of a test's lerobot-train run: 2 steps at batch 2, no dataloader workers, no wandb
TWO_STEPS = ("--steps=2", "--batch_size=2", "--num_workers=0", "--wandb.enable=false")


def train_two_steps(out: Path, *flags: str) -> Path:
    """The real lerobot-train, 2 steps at batch 2 into `out`; returns the checkpoint's pretrained_model/."""
    run_cli("lerobot-train", *flags, *TWO_STEPS, f"--output_dir={out}")
    return out / "checkpoints" / "last" / "pretrained_model"


# the fixture of each policy type's checkpoint written by lerobot-train, for a test run on both types
TRAINED_CHECKPOINT = {"simvla": "trained_checkpoint", "simvla2": "trained_simvla2_checkpoint"}


@pytest.fixture(scope="session")
def trained_checkpoint(tiny_dataset, tiny_smolvlm, tmp_path_factory) -> Path:
    """A `pretrained_model/` written by the real lerobot-train (2 steps)."""
    return train_two_steps(
        tmp_path_factory.mktemp("trained") / "run",
        "--policy.type=simvla",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
        *tiny_policy_flags(tiny_smolvlm),
    )


@pytest.fixture(scope="session")
def trained_simvla2_checkpoint(tiny_dataset, tiny_siglip, tiny_wordpiece, tmp_path_factory) -> Path:
    """A SimVLA 2.0 `pretrained_model/` written by the real lerobot-train (2 steps), offline."""
    return train_two_steps(
        tmp_path_factory.mktemp("trained_simvla2") / "run",
        *tiny_simvla2_flags(tiny_siglip, tiny_wordpiece),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
    )
