"""Hub round trip, offline: a checkpoint served from a Hugging Face cache laid out as huggingface_hub
lays it."""

import fnmatch
import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import TWO_STEPS, make_batch, render_card, run_cli

from lerobot_policy_simvla import SimVLAPolicy

REPO = "someone/simvla-tiny"
UPLOAD_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md"]  # what LeRobot's push_model_to_hub uploads


def offline_hub(checkpoint: Path, cache: Path, repo: str = REPO) -> Path:
    """models--<org>--<name>/{refs/main, snapshots/<sha>/...}: what snapshot_download leaves behind."""
    sha = "0123456789abcdef0123456789abcdef01234567"
    repo_dir = cache / f"models--{repo.replace('/', '--')}"
    snapshot = repo_dir / "snapshots" / sha
    shutil.copytree(checkpoint, snapshot)
    # point the base VLM at a hub id that is not available offline: loading must never need it
    config = json.loads((snapshot / "config.json").read_text())
    (snapshot / "config.json").write_text(
        json.dumps(config | {"vlm_model_name": "HuggingFaceTB/SmolVLM-500M-Instruct"})
    )
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(sha)
    return cache


def fine_tune_from_hub(repo: str, dataset: Path, out: Path, env: dict) -> Path:
    """`lerobot-train --policy.path=<hub id>` for two steps on the tiny dataset; its last checkpoint."""
    run_cli(
        "lerobot-train",
        f"--policy.path={repo}",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        *TWO_STEPS,
        f"--output_dir={out}",
        env=env,
    )
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="module")
def hub_cache(trained_checkpoint, tmp_path_factory) -> Path:
    return offline_hub(trained_checkpoint, tmp_path_factory.mktemp("hf") / "hub")


def test_checkpoint_is_self_contained_and_uploadable(trained_checkpoint):
    files = [
        p.relative_to(trained_checkpoint).as_posix() for p in trained_checkpoint.rglob("*") if p.is_file()
    ]
    assert "vlm/config.json" in files and "vlm/tokenizer.json" in files  # rebuild without the base VLM
    not_uploaded = [f for f in files if not any(fnmatch.fnmatch(f, p) for p in UPLOAD_PATTERNS)]
    assert not_uploaded == [], not_uploaded


def test_from_pretrained_hub_id_matches_local_dir(trained_checkpoint, hub_cache):
    local = SimVLAPolicy.from_pretrained(trained_checkpoint)
    hub = SimVLAPolicy.from_pretrained(REPO, cache_dir=hub_cache)
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    assert torch.equal(
        local.predict_action_chunk(batch, noise=noise), hub.predict_action_chunk(batch, noise=noise)
    )
    assert hub.config.vlm_model_name == "HuggingFaceTB/SmolVLM-500M-Instruct"  # named, never downloaded


def test_lerobot_eval_and_finetune_from_a_hub_id(hub_cache, tiny_dataset, tmp_path):
    env = {"HF_HUB_CACHE": str(hub_cache), "HF_HUB_OFFLINE": "1"}
    run_cli(
        "lerobot-eval",
        f"--policy.path={REPO}",
        "--env.type=dataset_replay",
        "--env.repo_id=local/tiny",
        f"--env.root={tiny_dataset}",
        "--env.episodes=[0]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
        env=env,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    tuned = SimVLAPolicy.from_pretrained(fine_tune_from_hub(REPO, tiny_dataset, tmp_path / "ft", env))
    assert int(tuned.training_forward_passes) == 2 + 2  # continued from the hub checkpoint's 2 steps


def test_model_card_describes_the_policy(trained_checkpoint, monkeypatch):
    monkeypatch.setattr(
        "huggingface_hub.ModelCard.validate", lambda self, *a, **k: None
    )  # an online hub service
    policy = SimVLAPolicy.from_pretrained(trained_checkpoint)
    policy.config.repo_id = REPO
    text = render_card(policy).text
    for fragment in [
        "SimVLA",
        "concat, hidden 32, depth 2, heads 4",
        "H = 10",
        "5 actions executed",
        f"lerobot-eval --policy.path={REPO}",
        "`local/tiny`",
    ]:
        assert fragment in text, fragment
