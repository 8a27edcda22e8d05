"""The benchmark's analytic FLOP model agrees with torch's FLOP counter (math SDPA) on a tiny SimVLA;
its tables."""

import pytest
import torch
from conftest import make_batch, make_config
from flops import counted_flops, simvla_flops  # benchmarks/, on sys.path by pyproject's pytest `pythonpath`
from report import memory_table

from lerobot_policy_simvla import SimVLAPolicy


@pytest.mark.parametrize("prefix_cache", [False, True])
def test_flop_model_matches_the_flop_counter(tiny_smolvlm, prefix_cache):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, prefix_cache=prefix_cache)).eval()
    batch = make_batch()
    del batch["action"], batch["action_is_pad"]
    batch = {k: v[:1] for k, v in batch.items()}  # the model is per chunk of batch 1
    counted, actions = counted_flops(lambda: policy.predict_action_chunk(batch))
    model = simvla_flops(policy.config, policy.vlm_config, n_views=2)
    assert actions.shape == (1, 10, 7)
    assert model["total"] == pytest.approx(counted, rel=1e-3)
    steps = policy.config.num_inference_steps
    assert model["head_all_steps"] == steps * model["head_per_step"]


def test_prefix_cache_is_cheaper_per_step(tiny_smolvlm):
    cfg = make_config(tiny_smolvlm)
    vlm_config = SimVLAPolicy(cfg).vlm_config
    full = simvla_flops(cfg, vlm_config, 2)
    cached = simvla_flops(make_config(tiny_smolvlm, prefix_cache=True), vlm_config, 2)
    assert cached["head_per_step"] < full["head_per_step"] and cached["vision"] == full["vision"]
    with pytest.raises(NotImplementedError):
        simvla_flops(make_config(tiny_smolvlm, conditioning="adaln"), vlm_config, 2)


def test_flop_model_reads_the_head_size_preset(tiny_smolvlm):
    """Without the three head overrides (the paper sizes), the head is head_size's preset."""
    vlm_config = SimVLAPolicy(make_config(tiny_smolvlm)).vlm_config
    unset = dict(head_hidden_size=None, head_depth=None, head_num_heads=None)
    for size, dims in (("small", (768, 12, 12)), ("large", (1024, 24, 16))):
        preset = simvla_flops(make_config(tiny_smolvlm, head_size=size, **unset), vlm_config, 2)
        given = simvla_flops(make_config(tiny_smolvlm, **dict(zip(unset, dims, strict=True))), vlm_config, 2)
        assert preset == given


def test_counted_flops_sees_attention():
    q = torch.randn(1, 2, 16, 8)
    flops, _ = counted_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q))
    assert flops == 4 * 16 * 16 * 8 * 2  # QKᵀ + A·V over 2 heads of width 8


def test_memory_table_ratios_are_against_the_first_row_that_fit():
    train = {
        ("SimVLA-L", "fp32", ()): {"status": "OOM", "mem_cap_gb": 19.0},
        ("SimVLA-L", "fp32", ("checkpointing",)): {
            "status": "ok",
            "step_median_s": 60.0,
            "optimizer_median_s": 3.0,
            "peak_gb": 16.0,
        },
        ("SimVLA-L", "fp32", ("checkpointing", "fused AdamW")): {
            "status": "ok",
            "step_median_s": 45.0,
            "optimizer_median_s": 1.0,
            "peak_gb": 12.0,
        },
    }
    rows = memory_table(train).splitlines()[2:]
    assert rows[0].split(" | ")[2:5] == ["none", "OOM", "—"] and "> 19.0" in rows[0]
    assert "checkpointing (ref)" in rows[1] and rows[1].endswith("| 1.00× | 1.00× |")
    assert rows[2].endswith("| 0.75× | 0.75× |")


def test_a_simvla_row_computes_in_the_precision_the_benchmark_gives_it(tmp_path, monkeypatch):
    """Each row's precision is set from outside (an autocast for the bf16 training rows), so a SimVLA row
    must not choose its own: with `dtype="auto"` its fp32 training row ran the policy's bf16 autocast on a
    CPU with bf16 units. A bf16-native probe here, and the fp32 row's Linear layers must compute in fp32."""
    import common  # benchmarks/

    from lerobot_policy_simvla import precision

    native = precision.Hardware("cpu", "a CPU with AMX", cpu_isa="AVX512", cpu_amx=True)
    monkeypatch.setattr(precision, "probe_hardware", lambda device: native)
    assets = common.build_assets(tmp_path)
    common.toy_vlms(assets)
    policy, pre = common.build_policy("SimVLA-S", "cpu", assets)
    policy.train()
    dtypes = set()
    for module in policy.modules():
        if isinstance(module, torch.nn.Linear):
            module.register_forward_hook(lambda m, i, out: dtypes.add(out.dtype))
    policy.forward(pre(common.raw_observation(2, chunk=policy.config.chunk_size)))
    assert dtypes == {torch.float32}


def test_with_no_precision_flag_the_benchmark_runs_what_the_device_computes_natively(monkeypatch):
    """--precisions native (the default): fp32, plus bf16 where bf16 is native; elsewhere the skipped bf16
    rows are named with the capability that decided (bench.py adds the measured GEMM rates)."""
    import common  # benchmarks/

    from lerobot_policy_simvla.precision import Hardware

    epyc = Hardware("cpu", "AMD EPYC", cpu_isa="AVX2")
    monkeypatch.setattr(common, "probe_hardware", lambda device: epyc)
    precisions, skipped = common.precisions_to_run("native", "cpu")
    assert precisions == ["fp32"] and "bf16 rows" in skipped and "AVX2 without AMX or AVX512-BF16" in skipped
    assert common.precisions_to_run("fp32,bf16", "cpu") == (["fp32", "bf16"], None)  # asked for: both
    zen5 = Hardware("cpu", "AMD EPYC", cpu_isa="AVX512", cpu_avx512_bf16=True)
    monkeypatch.setattr(common, "probe_hardware", lambda device: zen5)
    assert common.precisions_to_run("native", "cpu") == (["fp32", "bf16"], None)
