"""FSDP2 for real on the CPU: torch's own `fully_shard` on a 2-process gloo mesh, the policy's wrap units.

tests/fsdp2_probe.py shards a tiny SimVLA (the classes `fsdp_wrap_units` names, then the root), trains it
with the policy's own loss and optimizer groups, each rank on its half of a global batch, and saves and
resumes through torch.distributed.checkpoint (DCP). Its `reference` replays the same run unsharded in this
process. Negative controls, both in this process: without the gradient averaging (rank 0's gradient only)
the losses leave the tolerance after the first step, and a fresh policy at the resume step has other losses
than the resumed one, so neither comparison passes by itself.
"""

import json
from pathlib import Path

import fsdp2_probe
import pytest
from conftest import BIN, run_ranks

from lerobot_policy_simvla.modeling_simvla import fsdp_wrap_units

PROBE = Path(__file__).with_name("fsdp2_probe.py")
STEPS, SAVE_AFTER = 4, 2
TIMEOUT_S = 240
FP32 = dict(rel=1e-5, abs=1e-6)


def torchrun(vlm: Path, out: Path, *flags: str) -> list[dict]:
    """Both ranks' records."""
    cmd = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2", str(PROBE)]
    cmd += [f"--vlm={vlm}", f"--out={out}", f"--steps={STEPS}", *flags]
    run_ranks(cmd, TIMEOUT_S)
    return [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]


@pytest.fixture(scope="module")
def sharded(tiny_smolvlm, tmp_path_factory) -> tuple[Path, list[dict]]:
    """STEPS sharded steps, with a DCP save after SAVE_AFTER of them."""
    out = tmp_path_factory.mktemp("fsdp2")
    return out, torchrun(tiny_smolvlm, out, f"--save_after={SAVE_AFTER}")


def test_sharded_training_has_the_unsharded_losses(sharded, tiny_smolvlm):
    _, ranks = sharded
    assert [(m["rank"], m["world_size"], m["backend"]) for m in ranks] == [(0, 2, "gloo"), (1, 2, "gloo")]
    expected = fsdp2_probe.reference(str(tiny_smolvlm), STEPS)
    for meta, rank_expected in zip(ranks, expected, strict=True):
        assert meta["losses"] == pytest.approx(rank_expected, **FP32)
    # negative control: without averaging the ranks' gradients the trajectory leaves the tolerance
    unaveraged = fsdp2_probe.reference(str(tiny_smolvlm), STEPS, ranks=(0,))
    for meta, rank_unaveraged in zip(ranks, unaveraged, strict=True):
        assert meta["losses"][0] == pytest.approx(rank_unaveraged[0], **FP32)
        later = zip(meta["losses"][1:], rank_unaveraged[1:], strict=True)
        assert all(a != pytest.approx(b, **FP32) for a, b in later)


def test_each_rank_holds_half_of_every_parameter(sharded, tiny_smolvlm):
    _, ranks = sharded
    policy = fsdp2_probe.build_policy(str(tiny_smolvlm))  # unsharded, as each rank built it
    units = fsdp_wrap_units(policy.model)
    assert units == ["Block", "Idefics3EncoderLayer", "LlamaDecoderLayer"]
    for meta in ranks:  # every module of those classes was sharded as a unit of its own (2 layers each here)
        assert meta["units"] == units and sorted(meta["wrapped"]) == sorted(2 * units)
    params = dict(policy.named_parameters())
    assert ranks[0]["shards"].keys() == ranks[1]["shards"].keys() == params.keys()
    for name, p in params.items():
        rows = p.shape[0]
        per_row = p.numel() // rows
        first = (rows + 1) // 2  # dim 0 split, the first rank's part rounded up
        local = [meta["shards"][name] for meta in ranks]
        assert all(s["placements"] == "(Shard(dim=0),)" and s["shape"] == list(p.shape) for s in local)
        assert [s["local"] for s in local] == [first * per_row, (rows - first) * per_row], name


def test_dcp_resume_continues_the_trajectory(sharded, tiny_smolvlm, tmp_path):
    out, ranks = sharded
    ckpt = out / "ckpt"
    assert {p.name for p in ckpt.iterdir()} == {".metadata", "__0_0.distcp", "__1_0.distcp"}  # one shard each
    resumed = torchrun(tiny_smolvlm, tmp_path, f"--resume_from={ckpt}")
    for meta, full in zip(resumed, ranks, strict=True):
        assert meta["start"] == SAVE_AFTER
        assert meta["losses"] == pytest.approx(full["losses"][SAVE_AFTER:], **FP32)
    # negative control: a fresh policy at that step (nothing loaded) has other losses
    fresh = fsdp2_probe.reference(str(tiny_smolvlm), STEPS, start=SAVE_AFTER)
    for meta, rank_fresh in zip(resumed, fresh, strict=True):
        assert all(a != pytest.approx(b, **FP32) for a, b in zip(meta["losses"], rank_fresh, strict=True))


def test_simvla2_sharded_training_has_the_unsharded_losses(tiny_siglip, tiny_wordpiece, tmp_path):
    """SimVLA 2.0: its SigLIP tower's layers and the head's blocks are the units, each rank holds its half,
    and the losses are the unsharded run's (the random text embedding sharded with the root)."""
    ranks = torchrun(tiny_siglip, tmp_path, f"--tokenizer={tiny_wordpiece}")
    expected = fsdp2_probe.reference(str(tiny_siglip), STEPS, tokenizer=str(tiny_wordpiece))
    for meta, rank_expected in zip(ranks, expected, strict=True):
        assert meta["units"] == ["Block", "SiglipEncoderLayer"] and set(meta["wrapped"]) == set(meta["units"])
        assert meta["shards"]["model.vlm.text_embedding.weight"]["placements"] == "(Shard(dim=0),)"
        assert meta["losses"] == pytest.approx(rank_expected, **FP32)


def test_the_prefix_cache_under_fsdp2(tiny_smolvlm, tmp_path):
    """prefix_cache=True runs the context through each block's prefix pass. FSDP2's hooks, which
    gather a unit's parameters, run on module calls only, so the head calls that pass through the block's
    own call (`Block.forward(prefix=True)`); before, it failed with "aten.native_layer_norm.default got mixed
    torch.Tensor and DTensor". The same loss check as the default head."""
    ranks = torchrun(tiny_smolvlm, tmp_path, "--prefix_cache")
    expected = fsdp2_probe.reference(str(tiny_smolvlm), STEPS, prefix_cache=True)
    for meta, rank_expected in zip(ranks, expected, strict=True):
        assert meta["losses"] == pytest.approx(rank_expected, **FP32)
