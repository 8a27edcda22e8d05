"""The analytic FLOP model of SimVLA (`simvla_flops`) and torch's FLOP counter (`counted_flops`).

Counted: matrix multiplies only, 2 FLOP per multiply-add. A linear layer i -> o on n tokens costs 2·n·i·o;
attention with n_q queries over n_k keys, total width w (heads × head_dim), costs 2·n_q·n_k·w for QKᵀ plus
the same for A·V. Ignored (<1 %): norms, activations, softmax, rotary, embedding lookups, residual adds.
Padded text tokens and masked keys are counted: the kernels compute them. The LM is causal, but SDPA with
a mask computes the full square, so it is counted full.
"""


def _linear(n, i, o):
    return 2 * n * i * o


def _attention(n_q, n_k, width):
    return 4 * n_q * n_k * width


def _vit_layer(n, d, ff):  # SigLIP: q, k, v, o + 2-layer MLP
    return 4 * _linear(n, d, d) + _linear(n, d, ff) + _linear(n, ff, d) + _attention(n, n, d)


def _llama_layer(n, d, heads, kv_heads, head_dim, ff):  # GQA attention + gated (SwiGLU) MLP
    q, kv = heads * head_dim, kv_heads * head_dim
    return (
        _linear(n, d, q)
        + 2 * _linear(n, d, kv)
        + _linear(n, q, d)
        + 3 * _linear(n, d, ff)
        + _attention(n, n, q)
    )


def _head_block(n_q, n_k, d, mlp):  # SimVLA Block: fused qkv, proj, 2-layer MLP; queries n_q, keys n_k
    return (
        _linear(n_q, d, 3 * d)
        + _linear(n_q, d, d)
        + _linear(n_q, d, mlp)
        + _linear(n_q, mlp, d)
        + _attention(n_q, n_k, d)
    )


def simvla_flops(cfg, vlm_config, n_views: int) -> dict[str, float]:
    """FLOP of one `predict_action_chunk` (batch 1) of a SimVLA on a SmolVLM/Idefics3 backbone.

    Tokens: each view gives (S/p)² SigLIP patches, pixel-shuffled to (S/p)²/r² LM tokens; the LM sees
    [views | text] (text padded to tokenizer_max_length); the head sees [H action tokens | those L
    context tokens] (conditioning="concat"). prefix_cache=True runs the context stream
    through the head once (keys/values cached) and each Euler step only the H action tokens.
    """
    if cfg.conditioning != "concat":
        raise NotImplementedError("the FLOP model covers conditioning='concat' only")
    v, t = vlm_config.vision_config, vlm_config.text_config
    p, r = v.patch_size, vlm_config.scale_factor
    n_patch = (cfg.image_size // p) ** 2
    n_view_tokens = n_patch // r**2
    vision = n_views * (
        _linear(n_patch, 3 * p * p, v.hidden_size)  # patch-embedding conv
        + v.num_hidden_layers * _vit_layer(n_patch, v.hidden_size, v.intermediate_size)
    )
    connector = n_views * _linear(n_view_tokens, v.hidden_size * r * r, t.hidden_size)
    n_ctx = n_views * n_view_tokens + cfg.tokenizer_max_length
    head_dim = getattr(t, "head_dim", None) or t.hidden_size // t.num_attention_heads
    lm = t.num_hidden_layers * _llama_layer(
        n_ctx, t.hidden_size, t.num_attention_heads, t.num_key_value_heads, head_dim, t.intermediate_size
    )
    (d, depth, _), h = cfg.head_dims, cfg.chunk_size
    mlp = int(d * cfg.head_mlp_ratio)
    context_proj = _linear(n_ctx, t.hidden_size, d)
    io = _linear(h, cfg.action_dim + cfg.state_dim + cfg.head_time_dim, d) + _linear(h, d, cfg.action_dim)
    if cfg.prefix_cache:
        prefix = depth * _head_block(n_ctx, n_ctx, d, mlp)
        step = depth * _head_block(h, h + n_ctx, d, mlp) + io
    else:
        prefix, step = 0, depth * _head_block(h + n_ctx, h + n_ctx, d, mlp) + io
    parts = {
        "vision": vision,
        "connector": connector,
        "lm": lm,
        "head_context": context_proj + prefix,
        "head_per_step": step,
        "head_all_steps": cfg.num_inference_steps * step,
    }
    parts["total"] = vision + connector + lm + parts["head_context"] + parts["head_all_steps"]
    parts["lm_tokens"], parts["head_tokens"] = n_ctx, h + n_ctx
    return parts


def counted_flops(fn) -> tuple[float, object]:
    """torch's FLOP counter with the math SDPA kernel, so attention matmuls are visible to it."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with sdpa_kernel(SDPBackend.MATH), counter:
        out = fn()
    return counter.get_total_flops(), out
