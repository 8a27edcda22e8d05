"""simvla-export and --policy.runtime=onnxruntime (issue 49) on tiny models: the exported chunk matches the
torch policy's from the same noise (max |onnx − torch| ≤ 1e-4 × max(1, max |torch|)), and would not if the
export dropped the state or the flow time; int8 really quantises; every way an export can be wrong is refused.
"""

import fnmatch
import json
import shutil
import sys
import tomllib
from pathlib import Path

import onnx
import pytest
import torch
from conftest import make_batch, make_config, make_simvla2_config
from lerobot.policies.factory import get_policy_class
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from safetensors.torch import load_file, save_file

from lerobot_policy_simvla import SimVLAPolicy, action_head
from lerobot_policy_simvla.checkpoint import HUB_FILES, load_config
from lerobot_policy_simvla.onnx_runtime import EXPORT_DIR, MANIFEST, OnnxChunk, parity
from lerobot_policy_simvla.tools.export_onnx import INTEGER_MATMULS, TORCH_FLOOR, export, main


def saved_policy(path, vlm_dir, **overrides):
    """A tiny random SimVLA saved as a checkpoint, as lerobot-train's pretrained_model/ holds one."""
    torch.manual_seed(0)
    policy = SimVLAPolicy(make_config(vlm_dir, **overrides)).eval()
    policy.save_pretrained(path)
    return path


def onnx_policy(checkpoint, **overrides):
    """The checkpoint loaded as lerobot-eval loads it with --policy.runtime=onnxruntime."""
    config = load_config(checkpoint)
    for name, value in {"runtime": "onnxruntime", **overrides}.items():
        setattr(config, name, value)
    return get_policy_class(config.type).from_pretrained(checkpoint, config=config)


def chunks(checkpoint, batch, **overrides):
    """(onnx chunk, torch chunk) of one batch from the same noise."""
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(batch["observation.state"].shape[0], 10, 7, generator=g)
    torch_policy = get_policy_class(load_config(checkpoint).type).from_pretrained(checkpoint)
    torch_chunk = torch_policy.predict_action_chunk(batch, noise=noise)
    return onnx_policy(checkpoint, **overrides).predict_action_chunk(batch, noise=noise), torch_chunk


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_smolvlm):
    """The paper default (concat head, SmolVLM) at tiny size, exported in place by the command."""
    checkpoint = saved_policy(tmp_path_factory.mktemp("onnx") / "pretrained_model", tiny_smolvlm)
    main([str(checkpoint)])
    return checkpoint


def test_the_exported_chunk_matches_the_torch_chunk_from_the_same_noise(exported):
    manifest = json.loads((exported / EXPORT_DIR / MANIFEST).read_text())
    assert manifest["graphs"] == {"encoder": "encoder.onnx", "velocity": "velocity.onnx"}
    assert not manifest["int8"]
    assert manifest["opset"]["ai.onnx"] >= 18 and "torch.onnx" in manifest["exporter"]
    for graph in manifest["graphs"].values():
        onnx.checker.check_model(str(exported / EXPORT_DIR / graph))
    for batch_size in (1, 3):  # the batch is dynamic (the export traced batch 2)
        batch = make_batch(batch_size=batch_size) | {"task": ["pick up the black bowl"] * batch_size}
        got, expected = chunks(exported, batch)
        diff, bound = parity(got, expected)
        print(f"batch {batch_size}: max |onnx - torch| = {diff:.2e} (bound {bound:.2e})")
        assert got.shape == expected.shape == (batch_size, 10, 7) and diff <= bound


def test_select_action_runs_the_exported_graphs_through_the_action_queue(exported):
    policy, reference = onnx_policy(exported), SimVLAPolicy.from_pretrained(exported)
    assert isinstance(policy.sample_actions, OnnxChunk) and type(policy) is type(reference)
    policy.config.noise_seed = reference.config.noise_seed = 3  # the same noise in both
    batch = make_batch(batch_size=1)
    for _ in range(6):  # two chunks of n_action_steps = 5
        diff, bound = parity(policy.select_action(batch), reference.select_action(batch))
        assert diff <= bound


@pytest.mark.parametrize("dropped", ["state", "time"])
def test_parity_fails_when_the_export_drops_the_state_or_the_time(
    tmp_path, tiny_smolvlm, monkeypatch, dropped
):
    """A test-only mutation of the traced model: the parity check is sensitive to both inputs."""
    checkpoint = saved_policy(tmp_path / "pretrained_model", tiny_smolvlm)
    with monkeypatch.context() as m:
        if dropped == "time":
            m.setattr(action_head, "time_embedding", lambda t, dim: torch.zeros(t.shape[0], dim))
        else:
            observe = action_head.ActionHead.observe
            m.setattr(
                action_head.ActionHead,
                "observe",
                lambda self, z, mask, state: observe(self, z, mask, torch.zeros_like(state)),
            )
        export(str(checkpoint))  # its own check compares against the (equally mutated) torch model
    diff, bound = parity(*chunks(checkpoint, make_batch()))
    print(f"export without the {dropped}: max |onnx - torch| = {diff:.2e} (bound {bound:.2e})")
    assert diff > 100 * bound


def test_int8_quantises_the_head_matmuls_and_predicts_finite_chunks(exported, tmp_path):
    int8 = export(str(exported), out=str(tmp_path / "int8"), int8=True)
    manifest = json.loads((int8 / EXPORT_DIR / MANIFEST).read_text())
    graph = onnx.load(str(int8 / EXPORT_DIR / manifest["graphs"]["velocity"]))
    integer = [n.op_type for n in graph.graph.node if n.op_type in INTEGER_MATMULS]
    assert manifest["int8"] and len(integer) == manifest["integer_matmuls"] > 0
    assert not (int8 / EXPORT_DIR / "velocity.onnx").exists()  # only what the runtime reads
    got, expected = chunks(int8, make_batch())
    fp32, _ = chunks(exported, make_batch())
    error = (got - fp32).abs().max().item()
    print(
        f"int8: {len(integer)} integer matmuls; max |int8 - fp32| = {error:.3g}, "
        f"max |chunk| {fp32.abs().max():.3g}"
    )
    assert torch.isfinite(got).all() and 0 < error < 0.1 * fp32.abs().max()


@pytest.mark.parametrize(
    "overrides",
    [
        dict(conditioning="cross_attention"),
        dict(conditioning="adaln"),
        dict(prefix_cache=True),
        dict(empty_cameras=1),
        dict(mask_padding=False),
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()),
)
def test_every_head_variant_exports_in_parity(tmp_path, tiny_smolvlm, overrides):
    checkpoint = saved_policy(tmp_path / "pretrained_model", tiny_smolvlm, **overrides)
    export(str(checkpoint))
    batch = make_batch()
    if overrides.get("empty_cameras"):  # a camera missing: a black view the mask hides, as torch hides it
        batch.pop("observation.images.image2")
    diff, bound = parity(*chunks(checkpoint, batch))
    assert diff <= bound, (diff, bound)


def test_a_florence2_checkpoint_exports_in_parity(tmp_path, tiny_florence2):
    checkpoint = saved_policy(tmp_path / "pretrained_model", tiny_florence2)
    export(str(checkpoint))
    diff, bound = parity(*chunks(checkpoint, make_batch()))
    assert diff <= bound, (diff, bound)


def test_a_simvla2_checkpoint_exports_in_parity(tmp_path, tiny_siglip, tiny_wordpiece):
    from lerobot_policy_simvla import SimVLA2Policy

    torch.manual_seed(0)
    SimVLA2Policy(make_simvla2_config(tiny_siglip, tiny_wordpiece)).save_pretrained(tmp_path / "simvla2")
    export(str(tmp_path / "simvla2"))
    diff, bound = parity(*chunks(tmp_path / "simvla2", make_batch()))
    assert diff <= bound, (diff, bound)


def test_a_converted_authors_checkpoint_exports_in_parity(tmp_path, tiny_smolvlm):
    from test_convert import upstream_checkpoint

    from lerobot_policy_simvla.tools.convert import convert

    src, _ = upstream_checkpoint(tmp_path / "upstream", tiny_smolvlm)
    out = convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "converted"), vlm=str(tiny_smolvlm))
    export(str(out))
    g = torch.Generator().manual_seed(3)
    batch = {
        "observation.images.image": torch.rand(2, 3, 256, 256, generator=g),
        "observation.images.image2": torch.rand(2, 3, 256, 256, generator=g),
        "observation.state": torch.randn(2, 8, generator=g),
        "task": ["pick up the black bowl"] * 2,
    }
    diff, bound = parity(*chunks(out, batch))
    assert diff <= bound, (diff, bound)


def test_a_missing_stale_or_changed_export_is_refused(exported, tmp_path, tiny_smolvlm):
    plain = saved_policy(tmp_path / "plain", tiny_smolvlm)
    with pytest.raises(FileNotFoundError, match=r"no onnx/manifest.json: run `simvla-export .*\[onnx\]"):
        onnx_policy(plain)
    stale = tmp_path / "stale"
    shutil.copytree(exported, stale)
    weights = load_file(stale / "model.safetensors")
    weights["model.head.action_decoder.bias"] += 0.01  # trained since the export
    save_file(weights, stale / "model.safetensors")
    with pytest.raises(ValueError, match="is stale: .* export it again with `simvla-export"):
        onnx_policy(stale)
    with pytest.raises(ValueError, match="made with num_inference_steps=10, but the policy has .*=5"):
        onnx_policy(exported, num_inference_steps=5)
    with pytest.raises(ValueError, match="built without one: load it with SimVLAPolicy.from_pretrained"):
        SimVLAPolicy(make_config(tiny_smolvlm, runtime="onnxruntime")).predict_action_chunk(make_batch())


def test_a_missing_onnxruntime_names_the_extra(exported, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'lerobot_policy_simvla\[onnx\]'.*simvla-export"):
        onnx_policy(exported)


def test_the_onnx_extra_asks_for_the_torch_the_export_needs():
    """pyproject's onnx extra and simvla-export's refusal name the same torch floor."""
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    extra = pyproject["project"]["optional-dependencies"]["onnx"]
    assert "torch>=" + ".".join(map(str, TORCH_FLOOR)) in extra, extra


def test_an_older_torch_is_refused_before_any_export(exported, tmp_path, monkeypatch):
    """The exporters of torch 2.7, 2.9 and 2.10 fail on these graphs (scripts/check_floors.sh with ONNX=1):
    simvla-export names the floor at once instead of failing deep inside the exporter."""
    monkeypatch.setattr(torch, "__version__", "2.10.0+cpu")
    with pytest.raises(RuntimeError, match=r"needs torch >= 2\.11, and this is torch 2\.10\.0\+cpu"):
        export(str(exported), out=str(tmp_path / "copy"))
    assert not (tmp_path / "copy").exists()


@pytest.mark.parametrize(
    "flags,message",
    [
        (dict(compile_model=True), "torch's fast paths do not apply"),
        (dict(inference_bf16=True), "torch's fast paths do not apply"),
        (dict(rtc_config=RTCConfig(enabled=True)), "cannot run Real-Time Chunking"),
    ],
)
def test_the_onnx_runtime_refuses_what_it_cannot_run(tiny_smolvlm, flags, message):
    with pytest.raises(ValueError, match=message):
        make_config(tiny_smolvlm, runtime="onnxruntime", **flags)


def test_a_saved_or_pushed_exported_policy_carries_its_graphs(exported, tmp_path):
    """LeRobot's hub push (PreTrainedPolicy.push_to_hub) uploads what save_pretrained writes, and a hub
    checkpoint downloads HUB_FILES: both cover the export."""
    onnx_policy(exported).save_pretrained(tmp_path / "saved")
    saved = tmp_path / "saved"
    files = [p.relative_to(saved).as_posix() for p in saved.rglob("*") if p.is_file()]
    assert f"{EXPORT_DIR}/{MANIFEST}" in files and f"{EXPORT_DIR}/encoder.onnx" in files
    assert all(any(fnmatch.fnmatch(f, p) for p in HUB_FILES) for f in files), files
    diff, bound = parity(*chunks(saved, make_batch()))
    assert diff <= bound


def test_the_export_goes_into_another_directory_and_refuses_a_hub_cache(exported, tmp_path):
    out = export(str(exported), out=str(tmp_path / "copy"))
    assert (out / "model.safetensors").is_file() and (out / EXPORT_DIR / MANIFEST).is_file()
    diff, bound = parity(*chunks(out, make_batch()))
    assert diff <= bound
    with pytest.raises(ValueError, match="is a hub checkpoint .* give --out DIR"):
        export("someone/simvla-tiny")
