"""Fine-tuning a checkpoint on another robot through the real `lerobot-train --policy.path` (embodiment.py):
the layout follows the new dataset, the embodiment-dependent weights are adapted, everything else is the
checkpoint's, and loading without a training dataset (or resuming) stays strict."""

import json
import re
import shlex
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import TRAINED_CHECKPOINT, TWO_STEPS, assert_pinned, pin_for_this_cpu, run_cli
from lerobot.policies.factory import get_policy_class
from safetensors.torch import load_file

from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy
from lerobot_policy_simvla.checkpoint import load_config

FIXTURES = Path(__file__).parent / "fixtures"
FINE_TUNING_DOC = Path(__file__).parents[1] / "docs" / "fine_tuning.md"
# model.safetensors of the 2-step fine-tune below (golden concat checkpoint → its own layout), pinned at
# commit 331c418, before embodiment.py, on the CPU kind its metadata names (AuthenticAMD-AVX2); the pin for
# AuthenticAMD-AVX512-AVX512BF16 beside it was made at c3f6174 (the run at HEAD differed from the AVX2 pin by
# 1.1e-5 there, the same as c3f6174's). A same-layout fine-tune changes no bit.
PINNED = FIXTURES / "same_layout_fine_tune.safetensors"
ROBOTS = {  # name: (cameras, state = action dim, fps)
    "so101": (["front", "wrist"], 6, 30),
    "bimanual": (["top", "left_wrist", "right_wrist"], 14, 50),
}
# The tensors a new embodiment adapts (concat head); every other one must equal the checkpoint's.
ADAPTED = {
    "model.head.action_encoder.weight",
    "model.head.action_decoder.weight",
    "model.head.action_decoder.bias",
    "training_forward_passes",
}


def robot_dataset(root: Path, cameras: list[str], dim: int, fps: int) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    img = {"dtype": "image", "shape": (24, 24, 3), "names": ["height", "width", "channel"]}
    vec = {"dtype": "float32", "shape": (dim,), "names": [f"joint{i}" for i in range(dim)]}
    features = {f"observation.images.{c}": dict(img) for c in cameras}
    features |= {"observation.state": dict(vec), "action": dict(vec)}
    ds = LeRobotDataset.create(repo_id="local/robot", fps=fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(dim)
    for _ in range(2):
        for _ in range(12):
            state = rng.normal(size=dim).astype(np.float32)
            frame = {
                f"observation.images.{c}": rng.integers(0, 255, (24, 24, 3), dtype=np.uint8) for c in cameras
            }
            frame |= {"observation.state": state, "action": np.tanh(state + 0.5), "task": "fold the cloth"}
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def robots(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("robots")
    return {name: robot_dataset(root / name, *spec) for name, spec in ROBOTS.items()}


@pytest.fixture(scope="module")
def authors_converted(tiny_smolvlm, tmp_path_factory) -> Path:
    """The authors' release format (tests/test_convert.py's synthetic checkpoint), through simvla-convert."""
    from test_convert import upstream_checkpoint

    from lerobot_policy_simvla.tools.convert import convert

    src, _ = upstream_checkpoint(tmp_path_factory.mktemp("authors") / "up", tiny_smolvlm)
    return convert(
        str(src), str(src / "libero_norm.json"), str(src.parent / "converted"), vlm=str(tiny_smolvlm)
    )


def fine_tune(checkpoint: Path, root: Path, out: Path, *flags: str) -> tuple[Path, str]:
    proc = run_cli(
        "lerobot-train",
        f"--policy.path={checkpoint}",
        "--dataset.repo_id=local/robot",
        f"--dataset.root={root}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        *TWO_STEPS,
        f"--output_dir={out}",
        *flags,
    )
    return out / "checkpoints" / "last" / "pretrained_model", proc.stdout + proc.stderr


def test_a_same_layout_fine_tune_is_bit_identical_to_before(tiny_dataset, tmp_path):
    golden = FIXTURES / "golden_checkpoints" / "concat"
    tuned, log = fine_tune(golden, tiny_dataset, tmp_path / "ft", "--policy.dtype=float32")
    assert "new embodiment" not in log
    weights = load_file(tuned / "model.safetensors")
    pin = pin_for_this_cpu(PINNED)
    assert weights.keys() == load_file(pin).keys()
    for name, tensor in weights.items():
        assert_pinned(tensor, pin, name)


def replay_eval(checkpoint: Path, root: Path, out: Path) -> dict:
    run_cli(
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=dataset_replay",
        f"--env.root={root}",
        "--env.episodes=[1]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    )
    return json.loads((out / "replay_metrics.json").read_text())


@pytest.mark.parametrize(
    "policy_type,robot", [("simvla", "so101"), ("simvla", "bimanual"), ("simvla2", "so101")]
)
def test_a_libero_checkpoint_fine_tunes_onto_another_robot(policy_type, robot, robots, request, tmp_path):
    trained_checkpoint = request.getfixturevalue(TRAINED_CHECKPOINT[policy_type])
    cameras, dim, _ = ROBOTS[robot]
    chunk = {"so101": 10, "bimanual": 6}[robot]  # the bimanual run also shortens H (10 → 6)
    tuned, log = fine_tune(
        trained_checkpoint,
        robots[robot],
        tmp_path / "ft",
        "--policy.optimizer_lr=1e-12",
        f"--policy.chunk_size={chunk}",
        "--policy.n_action_steps=3",
    )
    line = next(x for x in log.splitlines() if "fine-tuning onto a new embodiment" in x)
    assert f"state 8 → {dim}, action 7 → {dim}" in line
    assert f"action_encoder.weight: action columns re-initialised (7 → {dim}), state columns re-" in line
    assert "time columns kept" in line and "action_decoder.bias" in line
    assert ("context rows follow chunk_size 10 → 6" in line) == (robot == "bimanual")

    before, after = (
        load_file(trained_checkpoint / "model.safetensors"),
        load_file(tuned / "model.safetensors"),
    )
    assert before.keys() == after.keys()
    adapted = ADAPTED | ({"model.head.pos_emb"} if robot == "bimanual" else set())
    for name in before.keys() - adapted:  # at lr 1e-12 two AdamW steps move a weight by ≤ 2e-12
        assert (after[name] - before[name]).abs().max() <= 1e-10, name
    hidden = before["model.head.context_proj.weight"].shape[0]
    assert after["model.head.action_encoder.weight"].shape == (hidden, 2 * dim + 32)
    time_columns = [w["model.head.action_encoder.weight"][:, -32:] for w in (before, after)]
    assert torch.equal(*time_columns)
    assert after["model.head.action_decoder.weight"].shape == (dim, hidden)
    assert int(after["training_forward_passes"]) == 2  # restarted at 0
    if robot == "bimanual":  # each context token keeps its row: new row 6 + i is old row 10 + i
        old, new = before["model.head.pos_emb"], after["model.head.pos_emb"]
        assert (new[:, :6] - old[:, :6]).abs().max() <= 1e-10
        assert (new[:, 6:508] - old[:, 10:]).abs().max() <= 1e-10

    config = load_config(tuned)
    assert config.type == policy_type and config.cameras == [f"observation.images.{c}" for c in cameras]
    assert config.state_dim == config.action_dim == dim and config.chunk_size == chunk
    policy = get_policy_class(policy_type).from_pretrained(tuned)  # strict
    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(tuned))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/robot", root=robots[robot])
    mean = pre.steps[-1].stats["observation.state"]["mean"]  # the new dataset's stats
    assert np.allclose(np.asarray(mean), ds.meta.stats["observation.state"]["mean"])
    sample = {k: v for k, v in ds[0].items() if k.startswith("observation") or k == "task"}
    frame = {k: v[None] if isinstance(v, torch.Tensor) else [v] for k, v in sample.items()}
    assert policy.predict_action_chunk(pre(frame)).shape == (1, chunk, dim)
    metrics = replay_eval(tuned, robots[robot], tmp_path / "eval")
    assert np.isfinite(metrics["aggregated"]["mse"]["action"])


def test_rename_map_keeps_the_checkpoints_camera_names(trained_checkpoint, robots, tmp_path):
    """--rename_map maps the new robot's cameras onto the checkpoint's names (the preprocessor renames the
    dataset's frames): the features follow the renamed dataset, and only the dims change."""
    rename = {
        "observation.images.front": "observation.images.image",
        "observation.images.wrist": "observation.images.image2",
    }
    tuned, log = fine_tune(
        trained_checkpoint, robots["so101"], tmp_path / "ft", f"--rename_map={json.dumps(rename)}"
    )
    line = next(x for x in log.splitlines() if "fine-tuning onto a new embodiment" in x)
    assert "(state 8 → 6, action 7 → 6):" in line  # the cameras are the checkpoint's
    assert SimVLAConfig.from_pretrained(tuned).cameras == [
        "observation.images.image",
        "observation.images.image2",
    ]


def doc_commands(doc: Path) -> list[list[str]]:
    """The shell commands of the first ```bash block of `doc`."""
    block = re.search(r"```bash\n(.*?)```", doc.read_text(), re.S).group(1)
    return [shlex.split(cmd) for cmd in block.replace("\\\n", " ").splitlines() if cmd.strip()]


def with_flags(args: list[str], **flags: str) -> list[str]:
    """`args` with each --key=value of `flags` replaced in place, or appended."""
    out = [a for a in args if a.split("=", 1)[0].lstrip("-") not in flags]
    return out + [f"--{k}={v}" for k, v in flags.items()]


def test_the_docs_fine_tune_the_authors_checkpoint_onto_an_so101(
    authors_converted, robots, tiny_smolvlm, tmp_path
):
    """docs/fine_tuning.md's commands, with the authors-format fixture and a local SO-101-shaped dataset in
    place of the placeholders, run from an empty directory as written (test sizes for steps and batch)."""
    up = authors_converted.parent / "up"
    so101 = str(robots["so101"])
    convert, train, evaluate = doc_commands(FINE_TUNING_DOC)
    assert [convert[0], train[0], evaluate[0]] == ["simvla-convert", "lerobot-train", "lerobot-eval"]
    convert = [str(up) if a == "YuankaiLuo/SimVLA-LIBERO" else a for a in convert]
    convert = [str(up / "libero_norm.json") if a == "libero_norm.json" else a for a in convert]
    run_cli(*convert, "--vlm", str(tiny_smolvlm), cwd=tmp_path)
    train = [a.replace("<user>/<so101_dataset>", "local/robot") for a in train]
    small = {"steps": "2", "batch_size": "2", "num_workers": "0", "wandb.enable": "false"}
    log = run_cli(*with_flags(train, **{"dataset.root": so101, **small}), cwd=tmp_path)
    log = log.stdout + log.stderr
    assert "state 8 → 6, action 7 → 6" in log and "authors_resize_via 224 → None" in log
    tuned = tmp_path / "outputs" / "so101" / "checkpoints" / "last" / "pretrained_model"
    assert SimVLAConfig.from_pretrained(tuned).authors_resize_via is None
    evaluate = [a.replace("<user>/<so101_dataset>", "local/robot") for a in evaluate]
    run_cli(*with_flags(evaluate, **{"env.root": so101}), cwd=tmp_path)
    metrics = json.loads((tmp_path / "outputs" / "so101_replay" / "replay_metrics.json").read_text())
    assert [r["episode_index"] for r in metrics["per_rollout"]] == [0, 1]


def test_a_resume_never_adapts(trained_checkpoint, robots, tmp_path):
    """--resume=true on a dataset of another layout fails at load, as before: only --policy.path adapts."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_checkpoint.parents[2], run, symlinks=True)
    proc = run_cli(
        "lerobot-train",
        f"--config_path={run / 'checkpoints/last/pretrained_model/train_config.json'}",
        "--resume=true",
        f"--dataset.root={robots['so101']}",
        f"--output_dir={run}",
        "--steps=3",
        check=False,
    )
    assert proc.returncode != 0
    assert "do not fit this model's shapes" in proc.stderr and "new embodiment" not in proc.stderr


def test_what_a_loaded_checkpoint_cannot_change(trained_checkpoint, robots, tiny_florence2):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/robot", root=robots["so101"])
    other_vlm = SimVLAConfig.from_pretrained(trained_checkpoint)
    other_vlm.vlm_model_name = str(tiny_florence2)
    with pytest.raises(ValueError, match="this checkpoint's VLM is"):
        SimVLAPolicy.from_pretrained(trained_checkpoint, config=other_vlm, dataset_meta=meta)
    no_state = SimpleNamespace(features={k: v for k, v in meta.features.items() if k != "observation.state"})
    with pytest.raises(ValueError, match="state feature 'observation.state' not found in input features"):
        SimVLAPolicy.from_pretrained(trained_checkpoint, dataset_meta=no_state)
    longer = SimVLAConfig.from_pretrained(trained_checkpoint)
    longer.chunk_size = 20  # outside a fine-tune the context's positions would shift
    with pytest.raises(ValueError, match="chunk_size=20, but this checkpoint was trained with 10"):
        SimVLAPolicy.from_pretrained(trained_checkpoint, config=longer)


def test_adaln_adapts_its_state_projection_and_keeps_its_time_mlp(tiny_smolvlm):
    """The rule on the AdaLN head, in process: the state enters through its own projection there."""
    from conftest import make_config
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_simvla.embodiment import adapt_weights

    old_config = make_config(tiny_smolvlm, conditioning="adaln")
    new_config = make_config(tiny_smolvlm, conditioning="adaln")
    new_config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (6,))
    old, new = SimVLAPolicy(old_config).state_dict(), SimVLAPolicy(new_config).state_dict()
    weights, notes = adapt_weights(old, new, old_config, new_config)
    assert notes == [
        "model.head.state_proj.weight: state columns re-initialised (8 → 6)",
        "training_forward_passes: restarted at 0",
    ]
    assert torch.equal(weights["model.head.state_proj.weight"], new["model.head.state_proj.weight"])
    for name in old.keys() - {"model.head.state_proj.weight"}:
        assert weights[name] is old[name] or name == "training_forward_passes"
    assert int(weights["training_forward_passes"]) == 0
    SimVLAPolicy(new_config).load_state_dict(weights, strict=True)
