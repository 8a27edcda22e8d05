"""LeRobot 0.6.1 (PyPI) and LeRobot main (the next release): every difference the plugin handles, tested.

.ci/run runs this file in both environments. A test of a feature that only one LeRobot has says so in its
skip reason; the other environment runs it. SIMVLA_OTHER_PYTHON (set by .ci/run) is the Python of the other
environment, for the checkpoints that must load across the two.
"""

import importlib.util
import inspect
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import (
    make_batch,
    make_config,
    run_cli,
    tiny_flags_of,
    tiny_policy_flags,
    tiny_policy_of,
    train_two_steps,
)
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_policy_simvla import SimVLAPolicy, compat
from lerobot_policy_simvla.compat import CARD_IS_A_POLICY_METHOD, SAVE_TAKES_STATE_DICT

ON_MAIN = hasattr(PreTrainedPolicy, "drop_queued_actions")  # the newest of main's policy hooks used here
only_main = pytest.mark.skipif(not ON_MAIN, reason="a LeRobot main feature: LeRobot 0.6.1 has none")
OTHER_PYTHON = os.environ.get("SIMVLA_OTHER_PYTHON")


# --- canary: what of LeRobot the plugin relies on ------------------------------------------------------
def _parameters(fn) -> list[str]:
    return list(inspect.signature(fn).parameters)


def _source_of(module: str) -> str:
    """A LeRobot module's text, without importing it (lerobot.envs.libero imports LIBERO itself)."""
    return Path(importlib.util.find_spec(module).origin).read_text()


def lerobot_contract() -> dict[str, bool]:
    """Each entry: a name, signature or private detail of LeRobot that the plugin reads (and where), and
    whether this LeRobot has it. A new LeRobot that changes one fails the canary with the entry's name."""
    from lerobot.async_inference import constants
    from lerobot.configs import PreTrainedConfig
    from lerobot.envs import utils as env_utils
    from lerobot.policies.common.flow_matching import euler_integrate
    from lerobot.policies.factory import make_policy
    from lerobot.processor import ProcessorStepRegistry
    from lerobot.utils import import_utils

    rtc_kwargs = {
        "rtc_processor",
        "rtc_enabled",
        "inference_delay",
        "prev_chunk_left_over",
        "execution_horizon",
    }
    step_names = {"rename_observations_processor", "device_processor", "normalizer_processor"}
    libero = _source_of("lerobot.envs.libero")
    c = {}
    c["PreTrainedPolicy._save_pretrained(self, save_directory[, state_dict]) (compat.py)"] = _parameters(
        PreTrainedPolicy._save_pretrained
    ) in (["self", "save_directory", "state_dict"], ["self", "save_directory"])
    c["PreTrainedConfig._save_pretrained(self, save_directory) (SimVLAConfig adds vlm/)"] = _parameters(
        PreTrainedConfig._save_pretrained
    ) == ["self", "save_directory"]
    c["euler_integrate(fn, noise, num_steps, *, rtc_processor, ...) (SimVLA.sample_actions)"] = (
        rtc_kwargs <= set(_parameters(euler_integrate))
    )
    c["make_policy fills config.action_feature_names from the dataset"] = "action_feature_names" in (
        inspect.getsource(make_policy)
    )
    c["processor steps registered by name (lerobot-eval and fine-tuning override them)"] = (
        step_names | {"unnormalizer_processor"}
    ) <= set(ProcessorStepRegistry.list())
    c["lerobot.envs.libero: _select_task_ids, TASK_SUITE_MAX_STEPS (envs/libero_pro_sim.py)"] = (
        "def _select_task_ids(" in libero and "TASK_SUITE_MAX_STEPS" in libero
    )
    c["lerobot.envs.utils: _LazyAsyncVectorEnv, parse_camera_names (envs/libero_pro_sim.py)"] = hasattr(
        env_utils, "_LazyAsyncVectorEnv"
    ) and hasattr(env_utils, "parse_camera_names")
    server = _source_of("lerobot.async_inference.policy_server")  # importing it writes logs/ into the cwd
    c["policy_server: SUPPORTED_POLICIES (a list from .constants), serve() (tools/policy_server.py)"] = (
        isinstance(constants.SUPPORTED_POLICIES, list)
        and "from .constants import SUPPORTED_POLICIES" in server
        and "\ndef serve(" in server
    )
    c["get_safe_default_video_backend's torchcodec fallback line (the train test's log check)"] = (
        "Falling back to 'pyav' as a default decoder."
        in inspect.getsource(import_utils.get_safe_default_video_backend)
    )
    if CARD_IS_A_POLICY_METHOD:  # LeRobot 0.6.1
        c["PreTrainedPolicy.generate_model_card(dataset_repo_id, ...) (SimVLAPolicy overrides it)"] = (
            _parameters(PreTrainedPolicy.generate_model_card)[1:]
            == ["dataset_repo_id", "model_type", "license", "tags", "cfg", "dataset_meta"]
        )
    else:
        from lerobot.common import train_utils

        takes = _parameters(train_utils.generate_model_card) == ["model_cfg", "cfg", "dataset_meta"]
        c["train_utils.generate_model_card(model_cfg, cfg, dataset_meta) (compat.py wraps it)"] = (
            takes and "generate_model_card(" in inspect.getsource(train_utils.publish_trained_model)
        )
    if ON_MAIN:
        from lerobot.distributed import factory

        c["set_fsdp_wrap_modules reads _fsdp_wrap_modules from the class (compat.class_with_wrap_units)"] = (
            'getattr(type(policy), "_fsdp_wrap_modules"' in inspect.getsource(factory.set_fsdp_wrap_modules)
        )
        c["PreTrainedPolicy._action_queue_attrs names _action_queue (drop_queued_actions)"] = (
            "_action_queue" in PreTrainedPolicy._action_queue_attrs
        )
        c["make_policy(..., defer_weight_load) (the DCP resume; checkpoint_vlm_dir)"] = (
            "defer_weight_load" in _parameters(make_policy)
        )
    return c


def test_canary_lerobot_names_and_signatures_the_plugin_relies_on():
    import lerobot

    broken = [name for name, ok in lerobot_contract().items() if not ok]
    assert not broken, f"LeRobot {lerobot.__version__} changed what the plugin relies on:\n  " + "\n  ".join(
        broken
    )


def test_the_compat_flags_match_this_lerobot():
    assert SAVE_TAKES_STATE_DICT is (not ON_MAIN)
    assert CARD_IS_A_POLICY_METHOD is (not ON_MAIN)


NOTHING_REPLACED = """
import inspect, logging, sys
from pathlib import Path
import lerobot_policy_simvla

plugin = Path(lerobot_policy_simvla.__file__).parent

def ours(value):  # a function of the plugin's, or a wrapper around one
    try:
        fns = [f for f in (value, inspect.unwrap(value)) if hasattr(f, "__code__")]
        return any(Path(f.__code__.co_filename).is_relative_to(plugin) for f in fns)
    except Exception:
        return False

replaced = []
for name, module in list(sys.modules.items()):
    if name.split(".")[0] != "lerobot":
        continue
    for attr, value in list(vars(module).items()):
        if isinstance(value, type) and value.__module__ == name:  # a LeRobot class: its methods too
            replaced += [f"{name}.{attr}.{m}" for m, v in vars(value).items() if ours(v)]
        elif ours(value):
            replaced.append(f"{name}.{attr}")
filters = {n: lg.filters for n, lg in logging.Logger.manager.loggerDict.items()
           if n.split(".")[0] == "lerobot" and isinstance(lg, logging.Logger) and lg.filters}
print("REPLACED", replaced, "FILTERS", filters)
"""


def test_importing_the_plugin_replaces_nothing_of_lerobots_and_adds_no_log_filter():
    """What LeRobot holds after `import lerobot_policy_simvla` (as its CLIs import plugins): no function of
    the plugin's in place of one of LeRobot's, on a module or a class, and no filter on its loggers."""
    proc = subprocess.run(
        [sys.executable, "-c", NOTHING_REPLACED], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "REPLACED [] FILTERS {}" in proc.stdout, proc.stdout[-3000:]


@only_main
def test_building_a_policy_wraps_mains_card_function_once(tiny_smolvlm):
    """compat.install_lerobot_patches, the one LeRobot name replaced: by SimVLAPolicy.__init__, idempotent."""
    from lerobot.common import train_utils

    SimVLAPolicy(make_config(tiny_smolvlm))
    card = train_utils.generate_model_card
    assert card._adds_simvla_section and not hasattr(card.__wrapped__, "__wrapped__")
    SimVLAPolicy(make_config(tiny_smolvlm))  # a second policy: nothing more is wrapped
    assert train_utils.generate_model_card is card


def test_a_policy_makes_lerobot_read_its_own_action_chunks_by_column_with_the_same_items(
    tiny_dataset, tiny_smolvlm, monkeypatch
):
    """compat.read_delta_frames_by_column (lerobot #4392): once a policy is built with a dataset's metadata
    (as lerobot-train builds it), a sample of that image dataset equals LeRobot's own, and its action chunk's
    frames no longer decode their camera images; another dataset in the process keeps LeRobot's query."""
    from lerobot.datasets import io_utils
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    decoded = []
    decode = io_utils.pil_to_chw_tensor
    monkeypatch.setattr(io_utils, "pil_to_chw_tensor", lambda img: decoded.append(1) or decode(img))
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", compat.LEROBOTS_DELTA_QUERY)  # LeRobot's own
    chunk = {"action": [i / 10 for i in range(10)]}
    ours_dataset, other = (
        LeRobotDataset("local/tiny", root=tiny_dataset, delta_timestamps=chunk) for _ in "ab"
    )

    def items_and_decodes(dataset):
        decoded.clear()
        items = [dataset[i] for i in (0, 3, 7)]
        return items, len(decoded)

    theirs, their_decodes = items_and_decodes(ours_dataset)
    SimVLAPolicy(make_config(tiny_smolvlm), dataset_meta=ours_dataset.meta)
    ours, our_decodes = items_and_decodes(ours_dataset)
    assert (their_decodes, our_decodes) == (3 * 2 * 11, 3 * 2)  # 2 cameras: of 1 + 10 frames, then of 1
    assert items_and_decodes(other)[1] == 3 * 2 * 11  # not trained by this plugin: LeRobot's query
    for a, b in zip(theirs, ours, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]) if isinstance(a[key], torch.Tensor) else a[key] == b[key], key


def test_every_lerobot_workaround_is_in_compat_with_what_retires_it():
    """compat.WORKAROUNDS names each workaround defined in compat.py, with the LeRobot behaviour it meets and
    the condition that retires it; no other module reads the command line, replaces a LeRobot name, or
    guards attribute writes (what a workaround looks like), so a new one elsewhere fails here."""
    import ast

    package = Path(compat.__file__).parent
    for name, (meets, retires) in compat.WORKAROUNDS.items():
        assert meets and retires, name
        assert re.search(rf"\b{name}\b", (package / "compat.py").read_text()), name
    assert "_action_queue" in inspect.getsource(SimVLAPolicy.reset)  # the load-bearing name in use
    found = []
    for file in sorted(package.rglob("*.py")):
        if file.name == "compat.py":
            continue
        tree = ast.parse(file.read_text())
        lerobot_names = {
            alias.asname or alias.name
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("lerobot")
            for alias in node.names
        }
        for node in ast.walk(tree):
            where = f"{file.relative_to(package)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, ast.Attribute) and node.attr in ("parse_arg", "argv", "get_path_arg"):
                found.append(f"{where} reads the command line ({node.attr})")
            if isinstance(node, ast.FunctionDef) and node.name == "__setattr__":
                found.append(f"{where} guards attribute writes")
            if isinstance(node, ast.Assign | ast.AugAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for t in targets:
                    root = t
                    while isinstance(root, ast.Attribute):
                        root = root.value
                    if t is not root and isinstance(root, ast.Name) and root.id in lerobot_names:
                        found.append(f"{where} replaces a LeRobot name ({ast.unparse(t)})")
    assert not found, "LeRobot workarounds outside compat.py:\n  " + "\n  ".join(found)


# --- FSDP2 wrap units, vlm/ with every save, the VLM of a DCP resume -------------------------------------
@pytest.mark.parametrize("backbone", ["tiny_smolvlm", "tiny_florence2", "tiny_siglip"])
def test_fsdp_wrap_units_name_layers_the_model_has_on_each_backbone(backbone, request):
    """LeRobot main reads `_fsdp_wrap_modules` from the class and accelerate raises on a name the model
    does not contain: the list is built from the backbone the policy loaded (SigLIP: SimVLA 2.0's)."""
    from accelerate.utils.dataclasses import get_module_class_from_name

    if backbone == "tiny_siglip":
        policy = tiny_policy_of("simvla2", request)
    else:
        policy = SimVLAPolicy(make_config(request.getfixturevalue(backbone)))
    units = type(policy)._fsdp_wrap_modules
    expected = {
        "tiny_smolvlm": ["Block", "Idefics3EncoderLayer", "LlamaDecoderLayer"],
        "tiny_florence2": ["BartEncoderLayer", "Block", "Florence2VisionBlock"],
        "tiny_siglip": ["Block", "SiglipEncoderLayer"],
    }[backbone]
    assert units == expected
    for name in units:
        assert get_module_class_from_name(policy, name) is not None, name


def test_two_policies_with_different_backbones_keep_their_own_wrap_units(tiny_smolvlm, tiny_florence2):
    """LeRobot main reads `_fsdp_wrap_modules` from type(policy): each backbone's policy has a class of its
    own (compat.class_with_wrap_units), so building a second policy does not change the first one's units."""
    smol = SimVLAPolicy(make_config(tiny_smolvlm))
    florence = SimVLAPolicy(make_config(tiny_florence2))
    assert "LlamaDecoderLayer" in type(smol)._fsdp_wrap_modules
    assert "BartEncoderLayer" in type(florence)._fsdp_wrap_modules
    assert isinstance(smol, SimVLAPolicy) and type(smol).__name__ == "SimVLAPolicy"
    assert type(SimVLAPolicy(make_config(tiny_smolvlm))) is type(smol)  # one class per set of units
    assert "_fsdp_wrap_modules" not in vars(SimVLAPolicy)  # the registered class itself is never written


def test_every_save_of_the_config_writes_vlm(tiny_smolvlm, tmp_path):
    """LeRobot main's DCP-only and PEFT checkpoints save the policy's config but not its weights file."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm))
    policy.config.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").is_file()
    assert (tmp_path / "vlm" / "config.json").is_file() and (tmp_path / "vlm" / "tokenizer.json").is_file()


def test_a_policy_built_from_a_checkpoints_config_takes_the_checkpoints_vlm(trained_checkpoint, tiny_dataset):
    """The DCP resume of LeRobot main builds the policy without from_pretrained; its VLM must come from the
    checkpoint's vlm/, not from `vlm_model_name` (here a folder that no longer exists)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_policy_simvla.checkpoint import load_config

    config = load_config(trained_checkpoint)
    config.pretrained_path = trained_checkpoint
    config.vlm_model_name = "/nonexistent/vlm"
    config.load_vlm_weights = True  # would download or fail if the checkpoint's vlm/ were not used
    if ON_MAIN:
        from lerobot.policies.factory import make_policy

        meta = LeRobotDatasetMetadata("local/tiny", root=tiny_dataset)
        policy = make_policy(config, ds_meta=meta, defer_weight_load=True)
    else:
        policy = SimVLAPolicy(config)
    reference = SimVLAPolicy.from_pretrained(trained_checkpoint)
    assert [n for n, _ in policy.named_parameters()] == [n for n, _ in reference.named_parameters()]


@only_main
def test_only_the_main_rank_writes_files(tiny_smolvlm, tmp_path, monkeypatch):
    """LeRobot main calls save_pretrained on every rank (FSDP2 gathers collectively): rank 0 writes."""
    import lerobot.distributed.utils as dist_utils

    policy = SimVLAPolicy(make_config(tiny_smolvlm))
    monkeypatch.setattr(dist_utils, "is_main_process", lambda: False)
    policy.save_pretrained(tmp_path / "other_rank")
    assert not (tmp_path / "other_rank").exists() or not any((tmp_path / "other_rank").iterdir())
    monkeypatch.setattr(dist_utils, "is_main_process", lambda: True)
    policy.save_pretrained(tmp_path / "rank0")
    assert (tmp_path / "rank0" / "model.safetensors").is_file() and (tmp_path / "rank0" / "vlm").is_dir()


# --- config fields across the two LeRobots ---------------------------------------------------------------
def test_action_feature_names_come_from_the_dataset(trained_checkpoint):
    from lerobot_policy_simvla.checkpoint import load_config

    assert load_config(trained_checkpoint).action_feature_names == [f"a{i}" for i in range(7)]


def test_a_config_with_a_field_of_a_newer_lerobot_names_the_field(trained_checkpoint, tmp_path):
    """LeRobot main's RTCConfig has `mode`; LeRobot 0.6.1 cannot read it and must say which field."""
    import shutil

    from lerobot_policy_simvla.checkpoint import load_config

    ckpt = tmp_path / "ckpt"
    shutil.copytree(trained_checkpoint, ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    config["rtc_config"] = {"enabled": True, "mode": "guided", "execution_horizon": 10}
    (ckpt / "config.json").write_text(json.dumps(config))
    if ON_MAIN:
        assert load_config(ckpt).rtc_config.mode == "guided"
    else:
        with pytest.raises(ValueError, match=r"`mode`.*not valid for RTCConfig.*newer LeRobot"):
            load_config(ckpt)


ACTIONS_OF = """
import json, sys, torch, lerobot
sys.path.insert(0, "tests")
from conftest import make_batch
import lerobot_policy_simvla
from lerobot.policies.factory import get_policy_class
kind = json.load(open(f"{sys.argv[1]}/config.json"))["type"]  # simvla or simvla2
policy = get_policy_class(kind).from_pretrained(sys.argv[1])
noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(0))
actions = policy.predict_action_chunk(make_batch(), noise=noise)
print("LEROBOT", lerobot.__version__, "ACTIONS", actions.flatten().tolist())
"""


def actions_under(python: str, checkpoint: Path) -> tuple[str, torch.Tensor]:
    """(LeRobot version, predicted actions at a fixed noise) of `checkpoint` loaded by `python`'s venv."""
    proc = subprocess.run(
        [python, "-c", ACTIONS_OF, str(checkpoint)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).parents[1],
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    version, actions = re.search(r"LEROBOT (\S+) ACTIONS (\[.*\])", proc.stdout).groups()
    return version, torch.tensor(json.loads(actions))


@pytest.mark.skipif(OTHER_PYTHON is None, reason="SIMVLA_OTHER_PYTHON (the other LeRobot's venv) not set")
@pytest.mark.parametrize("policy_type", ["simvla", "simvla2"])
def test_checkpoints_load_across_the_two_lerobots_with_the_same_actions(
    tiny_dataset, request, policy_type, tmp_path
):
    """Trained by this LeRobot's lerobot-train and by the other's; each loaded under both."""
    flags = [
        *tiny_flags_of(policy_type, request),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
    ]
    flags += ["--steps=2", "--batch_size=2", "--num_workers=0"]
    for trainer in (sys.executable, OTHER_PYTHON):
        out = tmp_path / Path(trainer).parents[1].name
        proc = subprocess.run(
            [
                str(Path(trainer).parent / "lerobot-train"),
                *flags,
                "--wandb.enable=false",
                f"--output_dir={out}",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr[-4000:]
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        (here_version, here), (there_version, there) = (
            actions_under(sys.executable, ckpt),
            actions_under(OTHER_PYTHON, ckpt),
        )
        assert here_version != there_version  # really two LeRobots
        assert torch.allclose(here, there, atol=1e-5), (trainer, (here - there).abs().max())


# --- the real lerobot-train on this LeRobot: the default precision, save, resume, fine-tune ---------------
def without_lerobots_torchcodec_block(log: str) -> str:
    """The log less what LeRobot logs where torchcodec is installed but its FFmpeg libraries are not (each
    lerobot-train run, docs/lerobot_versions.md): torchcodec's load error, then LeRobot's fallback line."""
    block = r"[^\n]*Could not load libtorchcodec.*?Falling back to 'pyav' as a default decoder\."
    return re.sub(block, "", log, flags=re.S)


def test_lerobot_train_by_default_then_resumes_and_fine_tunes(tiny_dataset, tiny_smolvlm, tmp_path):
    flags = [f for f in tiny_policy_flags(tiny_smolvlm) if not f.startswith("--policy.dtype")]  # the default
    common = ["--dataset.repo_id=local/tiny", f"--dataset.root={tiny_dataset}", "--num_workers=0"]
    common += ["--batch_size=2", "--wandb.enable=false", "--log_freq=1"]
    out = tmp_path / "run"
    proc = run_cli(
        "lerobot-train",
        "--policy.type=simvla",
        *flags,
        *common,
        "--steps=2",
        "--save_freq=2",
        f"--output_dir={out}",
    )
    log = proc.stdout + proc.stderr
    if ON_MAIN:  # no accelerate autocast: the policy's own, by the rule (test_precision.py)
        assert "'mixed_precision': 'no'" in log and "SimVLA trains " in log, log[-3000:]
    rest = without_lerobots_torchcodec_block(log)
    assert "Traceback" not in rest and "Likely causes" not in rest, rest[-3000:]
    resumed = run_cli(
        "lerobot-train",
        f"--config_path={out / 'checkpoints/last/pretrained_model/train_config.json'}",
        "--resume=true",
        "--steps=4",
    )
    assert "step:4 " in resumed.stdout + resumed.stderr
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert int(SimVLAPolicy.from_pretrained(ckpt).training_forward_passes) == 4
    tuned = train_two_steps(
        tmp_path / "ft", f"--policy.path={ckpt}", *common[:3], "--policy.push_to_hub=false"
    )
    assert (tuned / "vlm" / "tokenizer.json").is_file()
    assert int(SimVLAPolicy.from_pretrained(tuned).training_forward_passes) == 6


@only_main
def test_gradient_accumulation_counts_micro_batches_as_forward_passes(tiny_dataset, tiny_smolvlm, tmp_path):
    """`vlm_freeze_steps` and the per-step training noise count forward passes, one per micro-batch: under
    --accelerator.gradient_accumulation.steps=k an optimizer step is k of them (docs/distributed.md)."""
    ckpt = train_two_steps(
        tmp_path / "run",
        "--policy.type=simvla",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
        *tiny_policy_flags(tiny_smolvlm),
        "--accelerator.gradient_accumulation.steps=2",
    )
    assert int(SimVLAPolicy.from_pretrained(ckpt).training_forward_passes) == 2  # 2 loop steps = 1 update


@only_main
def test_ema_checkpoint_has_its_vlm_and_loads(tiny_dataset, tiny_smolvlm, tmp_path):
    import importlib.util

    assert importlib.util.find_spec("diffusers"), "--ema.enable needs the [ema] extra: pip install '.[ema]'"
    train_two_steps(
        tmp_path / "run",
        "--policy.type=simvla",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
        *tiny_policy_flags(tiny_smolvlm),
        "--ema.enable=true",
        "--ema.update_after_step=0",
    )
    ema = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model_ema"
    assert (ema / "vlm" / "config.json").is_file() and (ema / "policy_preprocessor.json").is_file()
    live = SimVLAPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last" / "pretrained_model")
    shadow = SimVLAPolicy.from_pretrained(ema)
    differs = [
        n
        for (n, a), (_, b) in zip(live.named_parameters(), shadow.named_parameters(), strict=True)
        if not torch.equal(a, b)
    ]
    assert differs, "the EMA copy equals the live weights: the shadow was not what got saved"
    noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(shadow.predict_action_chunk(make_batch(), noise=noise)).all()
