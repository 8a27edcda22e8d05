"""Inference fast paths keep the math: each flag gives the plain path's actions (bf16 within tolerance)."""

import math
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_batch, make_config, tiny_head, tiny_policy_of

import lerobot_policy_simvla
from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.action_head import ActionHead


def test_observation_only_work_happens_once_per_chunk(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, num_inference_steps=10)).eval()
    counts = {"context_proj": 0, "action_encoder": 0}
    for name in counts:
        getattr(policy.model.head, name).register_forward_hook(
            lambda *a, n=name: counts.__setitem__(n, counts[n] + 1)
        )
    policy.predict_action_chunk(make_batch())
    assert counts == {"context_proj": 1, "action_encoder": 10}


BOTH_TYPES = pytest.mark.parametrize("policy_type", ["simvla", "simvla2"])


def plain_and_fast_actions(request, policy_type: str, **flags):
    """Actions of the plain tiny policy of `policy_type` and of one with `flags`, same weights, same inputs
    and noise."""
    torch.manual_seed(0)
    plain = tiny_policy_of(policy_type, request).eval()
    fast = tiny_policy_of(policy_type, request, **flags).eval()
    fast.load_state_dict(plain.state_dict())
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    return plain.predict_action_chunk(batch, noise=noise), fast.predict_action_chunk(batch, noise=noise)


@pytest.mark.usefixtures("bf16_native")
@BOTH_TYPES
def test_bf16_inference_matches_fp32_within_bf16_tolerance(request, policy_type):
    a, b = plain_and_fast_actions(request, policy_type, inference_bf16=True)
    assert b.dtype == torch.float32
    assert not torch.equal(a, b)  # it really ran in bf16
    assert torch.allclose(a, b, atol=0.1, rtol=0.05), (a - b).abs().max()


@pytest.mark.usefixtures("bf16_native")
def test_bf16_weights_are_cast_once_and_stay_near_the_autocast_path(tiny_smolvlm):
    """The switch casts the weights when the policy is built instead of autocasting fp32 weights every chunk;
    an fp32 state dict loaded afterwards is rounded on the way in."""
    torch.manual_seed(0)
    plain = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    fast = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=True)).eval()
    assert {p.dtype for p in fast.parameters()} == {torch.bfloat16} and fast.inference_only  # at build
    fast.load_state_dict(plain.state_dict())
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    fp32 = plain.predict_action_chunk(batch, noise=noise)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the old path: fp32 weights under autocast
        autocast = plain.predict_action_chunk(batch, noise=noise)
    assert {p.dtype for p in plain.parameters()} == {torch.float32}  # off: nothing is cast
    assert torch.equal(plain.predict_action_chunk(batch, noise=noise), fp32)  # off: exactly the fp32 path
    cast = fast.predict_action_chunk(batch, noise=noise)
    assert {p.dtype for p in fast.parameters()} == {torch.bfloat16}
    assert not any(p.requires_grad for p in fast.parameters())  # inference-only from here on
    storage = [p.data_ptr() for p in fast.parameters()]
    assert torch.equal(fast.predict_action_chunk(batch, noise=noise), cast)
    assert [p.data_ptr() for p in fast.parameters()] == storage  # cast once, not per chunk
    assert (cast - autocast).abs().max() <= 0.05, (cast - autocast).abs().max()


@pytest.mark.usefixtures("bf16_native")
def test_bf16_inference_refuses_training_and_saving(tiny_smolvlm, tmp_path):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, inference_bf16=True))
    with pytest.raises(ValueError, match="cannot train: it was built with inference_bf16=True"):
        policy.forward(make_batch())
    policy.eval().predict_action_chunk(make_batch())
    with pytest.raises(ValueError, match="cannot save: it was built with inference_bf16=True"):
        policy.save_pretrained(tmp_path / "ckpt")


@BOTH_TYPES
def test_compiled_model_matches_plain(request, policy_type):
    a, b = plain_and_fast_actions(request, policy_type, compile_model=True)
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


def test_compiled_model_sees_weights_updated_in_place(tiny_smolvlm):
    """fp32 weights may still train (lerobot-train evaluates between steps), so they stay inputs of the
    compiled code: an in-place update reaches the next chunk. Only inference-only bf16 weights are frozen."""
    torch.manual_seed(0)
    plain = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    compiled = SimVLAPolicy(make_config(tiny_smolvlm, compile_model=True)).eval()
    compiled.load_state_dict(plain.state_dict())
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    compiled.predict_action_chunk(batch, noise=noise)
    with torch.no_grad():  # what an optimizer step does
        for p, q in zip(plain.parameters(), compiled.parameters(), strict=True):
            p.add_(0.01)
            q.add_(0.01)
    a, b = plain.predict_action_chunk(batch, noise=noise), compiled.predict_action_chunk(batch, noise=noise)
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


@pytest.mark.usefixtures("bf16_native")
@BOTH_TYPES
def test_compiled_model_on_frozen_bf16_weights_matches_eager_bf16(request, policy_type):
    """bf16 + compile_model: inductor folds the inference-only weights in (freezing); same actions."""
    eager = plain_and_fast_actions(request, policy_type, inference_bf16=True)[1]
    compiled = plain_and_fast_actions(request, policy_type, inference_bf16=True, compile_model=True)[1]
    assert (eager - compiled).abs().max() <= 0.02, (eager - compiled).abs().max()


def masked_reference(head: ActionHead, z, token_mask, state, x_t, t):
    """Full [actions | context] sequence with an explicit (S × S) mask: context rows never see actions."""
    from lerobot_policy_simvla.action_head import time_embedding

    b, h, _ = x_t.shape
    temb = time_embedding(t, head.time_dim)
    tokens = torch.cat([x_t, state[:, None].expand(b, h, -1), temb[:, None].expand(b, h, -1)], -1)
    x = torch.cat([head.action_encoder(tokens), head.context_proj(z)], 1)
    x = x + head.pos_emb[:, : x.shape[1]]
    n = x.shape[1]
    allowed = torch.ones(b, n, n, dtype=torch.bool)
    allowed[:, h:, :h] = False  # context queries cannot attend action keys
    allowed &= torch.cat([torch.ones(b, h, dtype=torch.bool), token_mask], 1)[:, None, :]
    for blk in head.blocks:
        q, k, v = blk.attn.qkv(blk.norm1(x)).view(b, n, 3, 4, -1).permute(2, 0, 3, 1, 4)
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        att = scores.masked_fill(~allowed[:, None], float("-inf")).softmax(-1) @ v
        x = x + blk.attn.proj(att.transpose(1, 2).reshape(b, n, -1))
        x = x + blk.mlp(blk.norm2(x))
    return head.action_decoder(head.norm(x[:, :h]))


def test_prefix_cache_variant_equals_its_masked_full_sequence():
    head = tiny_head(depth=3, prefix_cache=True)
    z, state, x_t, t = torch.randn(2, 12, 24), torch.randn(2, 8), torch.randn(2, 10, 7), torch.rand(2)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 9:] = False
    ctx = head.observe(z, mask, state)
    assert len(ctx.prefix_kv) == 3  # context keys/values computed once, then reused by every Euler step
    assert torch.allclose(
        head.velocity(ctx, x_t, t), masked_reference(head, z, mask, state, x_t, t), atol=1e-5
    )
    full = ActionHead(
        action_dim=7, state_dim=8, context_dim=24, chunk_size=10, hidden_size=32, depth=3, num_heads=4
    )
    full.load_state_dict(head.state_dict())  # same weights, paper layout: context does see actions -> differs
    assert not torch.allclose(
        full.eval().velocity(full.observe(z, mask, state), x_t, t),
        head.velocity(ctx, x_t, t),
        atol=1e-4,
    )


@pytest.mark.parametrize("conditioning", ["concat", "cross_attention", "adaln"])
def test_gradient_checkpointing_gives_the_same_loss_and_gradients(tiny_smolvlm, conditioning):
    torch.manual_seed(0)
    plain = SimVLAPolicy(make_config(tiny_smolvlm, conditioning=conditioning, head_dropout=0.0)).train()
    ckpt = SimVLAPolicy(
        make_config(tiny_smolvlm, conditioning=conditioning, head_dropout=0.0, gradient_checkpointing=True)
    ).train()
    ckpt.load_state_dict(plain.state_dict())
    batch = make_batch()
    la, _ = plain.forward(batch)
    lb, _ = ckpt.forward(batch)
    la.backward()
    lb.backward()
    assert torch.allclose(la, lb, atol=1e-6)
    for (name, p), q in zip(plain.named_parameters(), ckpt.parameters(), strict=True):
        assert torch.allclose(p.grad, q.grad, atol=1e-5), name


def test_fused_adamw_follows_the_same_trajectory(tiny_smolvlm):
    """optimizer_fused swaps in torch's fused AdamW kernel: same update rule, so the same parameters after
    a few steps (up to float rounding), through the same preset LeRobot's trainer builds."""
    torch.manual_seed(0)
    policies = [
        SimVLAPolicy(make_config(tiny_smolvlm, head_dropout=0.0, optimizer_fused=fused)).train()
        for fused in (False, True)
    ]
    policies[1].load_state_dict(policies[0].state_dict())
    initial = [p.detach().clone() for p in policies[0].parameters()]
    optimizers = [p.config.get_optimizer_preset().build(p.get_optim_params()) for p in policies]
    assert [o.defaults["fused"] for o in optimizers] == [None, True]
    assert [g["lr"] for g in optimizers[1].param_groups] == [2e-4, 2e-5]  # both groups, VLM at 0.1x
    for step in range(3):
        for policy, opt in zip(policies, optimizers, strict=True):
            opt.zero_grad()
            policy.forward(make_batch(seed=step))[0].backward()
            opt.step()
    for (name, a), b, start in zip(
        policies[0].named_parameters(), policies[1].parameters(), initial, strict=True
    ):
        assert not torch.equal(a, start), f"{name} did not train"
        if name.endswith("attn.qkv.bias"):  # the key bias's gradient is 0 up to rounding (softmax is shift-
            keep = torch.ones_like(a, dtype=torch.bool)  # invariant), and Adam normalises that rounding noise
            keep[a.numel() // 3 : 2 * a.numel() // 3] = False
            a, b = a[keep], b[keep]
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-5), name


NO_CUDA = "needs a CUDA GPU: no CUDA device visible"
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)


@needs_cuda
@pytest.mark.parametrize(
    "variant",
    [
        {},
        {"prefix_cache": True},
        {"conditioning": "cross_attention"},
        {"conditioning": "adaln"},
        {"inference_bf16": True},
    ],
)
def test_cuda_graph_replays_the_plain_path(tiny_smolvlm, variant):
    torch.manual_seed(0)
    plain = SimVLAPolicy(make_config(tiny_smolvlm, device="cuda", **variant)).cuda().eval()
    graphed = SimVLAPolicy(make_config(tiny_smolvlm, device="cuda", cuda_graph=True, **variant)).cuda().eval()
    graphed.load_state_dict(plain.state_dict())
    for batch_size, seed in [(2, 0), (2, 1), (4, 2)]:  # replay with new inputs, then a new shape (re-capture)
        batch = {
            k: v.cuda() if torch.is_tensor(v) else v for k, v in make_batch(batch_size, seed=seed).items()
        }
        noise = torch.randn(batch_size, 10, 7, device="cuda")
        a, b = (
            plain.predict_action_chunk(batch, noise=noise),
            graphed.predict_action_chunk(batch, noise=noise),
        )
        assert torch.allclose(a, b, atol=1e-5), (variant, batch_size, (a - b).abs().max())
    with torch.no_grad():  # in-place weight updates (fine-tuning between evals) reach the captured graph
        for p, q in zip(plain.parameters(), graphed.parameters(), strict=True):
            p.add_(0.01)
            q.add_(0.01)
    assert torch.allclose(
        plain.predict_action_chunk(batch, noise=noise),
        graphed.predict_action_chunk(batch, noise=noise),
        atol=1e-5,
    )


def cuda_eager_and_fast_actions(vlm, **flags):
    """On CUDA: actions of the fp32 eager policy and of one with `flags`, same weights, inputs and noise, for
    two batches (the second one replays what the first compiled or cast)."""
    torch.manual_seed(0)
    eager = SimVLAPolicy(make_config(vlm, device="cuda")).cuda().eval()
    fast = SimVLAPolicy(make_config(vlm, device="cuda", **flags)).cuda().eval()
    fast.load_state_dict(eager.state_dict())
    pairs = []
    for seed in (0, 1):
        batch = {k: v.cuda() if torch.is_tensor(v) else v for k, v in make_batch(seed=seed).items()}
        noise = torch.randn(2, 10, 7, device="cuda")
        pairs.append(
            (eager.predict_action_chunk(batch, noise=noise), fast.predict_action_chunk(batch, noise=noise))
        )
    return pairs


@needs_cuda
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_bf16_inference_on_cuda_matches_fp32_eager_within_bf16_tolerance(tiny_smolvlm, compiled):
    """bf16 weights (cuBLAS bf16 GEMMs, bf16 SDPA), eager or compiled: bf16 keeps 8 bits of mantissa, so
    each op rounds at about 0.4 % and the 10 Euler steps add up; the bound is the CPU test's (atol 0.1,
    rtol 0.05)."""
    for a, b in cuda_eager_and_fast_actions(tiny_smolvlm, inference_bf16=True, compile_model=compiled):
        assert b.dtype == torch.float32 and b.is_cuda
        assert not torch.equal(a, b)  # it really ran in bf16
        assert torch.allclose(a, b, atol=0.1, rtol=0.05), (a - b).abs().max()


@needs_cuda
def test_compiled_model_on_cuda_matches_fp32_eager(tiny_smolvlm):
    """Inductor's Triton kernels fuse and reorder fp32 reductions (norms, softmax), so the last bits differ
    from eager's; TF32 stays off (torch's default), so the matmuls are full fp32 on both sides."""
    assert not torch.backends.cuda.matmul.allow_tf32
    for a, b in cuda_eager_and_fast_actions(tiny_smolvlm, compile_model=True):
        assert b.is_cuda
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max()


def test_graph_replay_is_refused_on_a_cpu_and_with_compile(tiny_smolvlm):
    """Runs on a CPU, so its name avoids "cuda_graph", which the mutation run deselects (pyproject.toml)."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm, cuda_graph=True)).eval()
    with pytest.raises(ValueError, match="cuda_graph=True needs the policy on a CUDA device"):
        policy.predict_action_chunk(make_batch())
    with pytest.raises(ValueError, match="cuda_graph and compile_model are alternatives"):
        make_config(tiny_smolvlm, cuda_graph=True, compile_model=True)


# --- the predict path: one host sync per chunk, one graph -------------------------------------------------
PACKAGE = str(Path(lerobot_policy_simvla.__file__).parent)
SYNCS = ("__bool__", "__int__", "__float__", "item", "tolist", "cpu", "numpy")  # each waits for the device


def count_plugin_syncs(monkeypatch) -> list[str]:
    """Patch every Tensor method that reads a value on the host; record each call whose nearest caller
    outside torch is this package's code (transformers' and LeRobot's own calls are theirs)."""
    sites: list[str] = []
    torch_dir = str(Path(torch.__file__).parent)

    def counted(name, original):
        def method(self, *args, **kwargs):
            frame = sys._getframe(1)
            while frame is not None and frame.f_code.co_filename.startswith(torch_dir):
                frame = frame.f_back
            if frame is not None and frame.f_code.co_filename.startswith(PACKAGE):
                sites.append(f"{Path(frame.f_code.co_filename).name}:{frame.f_lineno} {name}")
            return original(self, *args, **kwargs)

        return method

    for name in SYNCS:
        monkeypatch.setattr(torch.Tensor, name, counted(name, getattr(torch.Tensor, name)))
    return sites


def test_the_second_chunk_of_an_episode_reads_the_device_once(tiny_smolvlm, monkeypatch):
    """Keys, shapes and dtypes are checked on the host; every value check (NaN, pixel range) is one fused
    device result read once. Two cameras, padded text, the default concat head."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    batch = make_batch(batch_size=1)
    for _ in range(policy.config.n_action_steps):  # the first chunk: the tokenizer cache fills
        policy.select_action(batch)
    sites = count_plugin_syncs(monkeypatch)
    for _ in range(policy.config.n_action_steps):  # the second chunk, and the queue it fills
        policy.select_action(batch)
    assert len(sites) == 1 and "checks.py" in sites[0], sites


def test_a_nan_arriving_mid_episode_still_fails_with_its_key(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    batch = make_batch(batch_size=1)
    for _ in range(policy.config.n_action_steps):
        policy.select_action(batch)
    batch["observation.images.image2"][0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="observation.images.image2 contains NaN"):
        policy.select_action(batch)


@pytest.mark.parametrize("side", [64, 48, 40])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_full_image_positions_are_the_vision_embeddings_own(tiny_smolvlm, side, dtype):
    """Our position ids for an unpadded image equal what Idefics3's embeddings compute with a full patch mask
    (its boolean-indexing path), at every image size the grid is bucketed from, in fp32 and bf16."""
    from lerobot_policy_simvla.vlm import full_image_positions

    policy = SimVLAPolicy(make_config(tiny_smolvlm))
    embeddings = policy.model.vlm.model.vision_model.embeddings.to(dtype)
    pixels = torch.rand(2, 3, side, side).to(dtype)
    n = side // embeddings.patch_size
    theirs = embeddings(pixels, patch_attention_mask=torch.ones(2, n, n, dtype=torch.bool))
    ours = embeddings.patch_embedding(pixels).flatten(2).transpose(1, 2)
    ours = ours + embeddings.position_embedding(full_image_positions(embeddings, pixels))
    assert torch.equal(ours, theirs)


def test_view_tokens_equal_the_vision_models_own_forward(tiny_smolvlm):
    vlm = SimVLAPolicy(make_config(tiny_smolvlm)).model.vlm
    pixels = torch.rand(3, 3, 48, 48)
    theirs = vlm.model.connector(vlm.model.vision_model(pixel_values=pixels).last_hidden_state)
    assert torch.equal(vlm.view_tokens(pixels), theirs)


@pytest.mark.parametrize(
    "vlm, flags",
    [
        ("tiny_smolvlm", {}),
        ("tiny_smolvlm", {"prefix_cache": True}),
        ("tiny_smolvlm", {"conditioning": "cross_attention"}),
        ("tiny_smolvlm", {"conditioning": "adaln"}),
        ("tiny_smolvlm", {"empty_cameras": 1}),
        ("tiny_florence2", {}),
        ("tiny_siglip", {"mask_padding": True}),
        ("tiny_siglip", {"mask_padding": True, "empty_cameras": 1}),
    ],
    ids=[
        "concat",
        "prefix cache",
        "cross_attention",
        "adaln",
        "an empty view",
        "florence2",
        "simvla2",
        "simvla2, an empty view",
    ],
)
def test_views_to_actions_trace_as_one_graph(request, vlm, flags):
    """The model's tensors-to-actions function (resize and normalisation of the views, the VLM, the Euler
    loop) has no graph break: torch.compile(fullgraph=True) accepts it (the eager backend: tracing only).
    tiny_siglip: SimVLA 2.0 (its vision tower and instruction embedding)."""
    if vlm == "tiny_siglip":
        policy = tiny_policy_of("simvla2", request, **flags).eval()
    else:
        policy = SimVLAPolicy(make_config(request.getfixturevalue(vlm), **flags)).eval()
    inputs = policy.prepare_inputs(make_batch(batch_size=1, size=48))  # resized to 64 inside the graph
    noise = torch.randn(1, policy.config.chunk_size, policy.config.action_dim)
    assert inputs.text_mask is not None and not inputs.text_mask.all()  # padded text: a real mask
    graph = torch.compile(policy.model.sample_actions, fullgraph=True, backend="eager", dynamic=False)
    with torch.no_grad():
        assert torch.allclose(graph(inputs, noise), policy.model.sample_actions(inputs, noise), atol=1e-5)


def test_rollouts_compile_wrapper_is_declined_when_compile_model_compiles_the_model(tiny_smolvlm):
    """lerobot-rollout --use_torch_compile sets compile_model, then wraps predict_action_chunk itself (which
    would trace the tokenizer): the policy keeps its own method and the compiled tensors-to-actions one."""
    from lerobot.rollout.context import _wrap_predict_action_chunk_with_torch_compile as rollout_wrap

    compiled = SimVLAPolicy(make_config(tiny_smolvlm, compile_model=True))
    assert rollout_wrap(compiled, backend="inductor", mode="default")
    assert compiled.predict_action_chunk.__func__ is SimVLAPolicy.predict_action_chunk
    plain = SimVLAPolicy(make_config(tiny_smolvlm))  # a user's own wrapper, without compile_model, is kept
    rollout_wrap(plain, backend="inductor", mode="default")
    assert plain.predict_action_chunk._torchdynamo_orig_callable == SimVLAPolicy.predict_action_chunk.__get__(
        plain
    )
