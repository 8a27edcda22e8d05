"""The SimVLA action transformer (paper §3.2): a vanilla pre-LN transformer that maps
(VLM tokens Z_t, proprio s_t, flow time t, noised chunk x_t) to a flow-matching velocity.

Three ways to inject the condition (paper §4.1 "Information injection", Table 6):
  concat           [action tokens | projected Z_t] in one self-attention sequence (default, authors' layout);
  cross_attention  action tokens self-attend, then cross-attend to projected Z_t;
  adaln            DiT blocks modulated by time + pooled Z_t + proprio (zero-init applied, unlike upstream).

`encode_context` does everything that depends only on the observation, once per chunk;
`velocity` is what the Euler loop calls.
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

CONDITIONING_MODES = ("concat", "cross_attention", "adaln")


def time_embedding(t: torch.Tensor, dim: int, max_period: float = 100.0) -> torch.Tensor:
    """Sinusoid of the raw flow time t in [0, 1]: [cos(t·f_k), sin(t·f_k)], f_k = max_period^(−k/(dim/2))."""
    half = dim // 2
    freqs = max_period ** (-torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.cos(), angles.sin()], dim=-1)


class Attention(nn.Module):
    """Multi-head attention on SDPA. Queries from x; keys/values from x, or from `context` (cross-attention),
    optionally extended with precomputed `extra_kv` (the cached context of the prefix-cache variant)."""

    def __init__(self, dim: int, num_heads: int, dropout: float, cross: bool = False):
        super().__init__()
        self.num_heads, self.dropout, self.cross = num_heads, dropout, cross
        if cross:
            self.q, self.kv = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor, n: int) -> torch.Tensor:
        b, s, _ = x.shape
        return x.view(b, s, n, self.num_heads, -1).permute(2, 0, 3, 1, 4)  # (n, B, heads, S, head_dim)

    def forward(self, x, key_mask=None, context=None, extra_kv=None):
        if self.cross:
            q = self._heads(self.q(x), 1)[0]
            k, v = self._heads(self.kv(context), 2)
        else:
            q, k, v = self._heads(self.qkv(x), 3)
        if extra_kv is not None:
            k, v = torch.cat([k, extra_kv[0]], dim=2), torch.cat([v, extra_kv[1]], dim=2)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).flatten(2)), (k, v)


class MLP(nn.Module):
    def __init__(self, dim: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, int(dim * mlp_ratio)), nn.Linear(int(dim * mlp_ratio), dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        return self.drop(self.fc2(self.drop(F.gelu(self.fc1(x), approximate="tanh"))))


class Block(nn.Module):
    """Pre-LN block; with `cross=True` a cross-attention sub-layer sits between self-attention and MLP."""

    def __init__(self, dim, num_heads, mlp_ratio, dropout, cross=False):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn, self.mlp = Attention(dim, num_heads, dropout), MLP(dim, mlp_ratio, dropout)
        if cross:
            self.norm_cross, self.cross_attn = nn.LayerNorm(dim), Attention(dim, num_heads, dropout, cross=True)

    def forward(self, x, key_mask=None, extra_kv=None, context=None, context_mask=None):
        h, kv = self.attn(self.norm1(x), key_mask=key_mask, extra_kv=extra_kv)
        x = x + h
        if context is not None:
            x = x + self.cross_attn(self.norm_cross(x), key_mask=context_mask, context=context)[0]
        return x + self.mlp(self.norm2(x)), kv


class AdaLNBlock(nn.Module):
    """DiT block: LayerNorms without affine, shift/scale/gate from the condition vector, zero-initialised."""

    def __init__(self, dim, num_heads, mlp_ratio, dropout):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn, self.mlp = Attention(dim, num_heads, dropout), MLP(dim, mlp_ratio, dropout)
        self.modulation = nn.Linear(dim, 6 * dim)

    def forward(self, x, cond):
        s1, c1, g1, s2, c2, g2 = self.modulation(F.silu(cond))[:, None].chunk(6, dim=-1)
        x = x + g1 * self.attn(self.norm1(x) * (1 + c1) + s1)[0]
        return x + g2 * self.mlp(self.norm2(x) * (1 + c2) + s2)


@dataclass
class Context:
    """Observation-only quantities, computed once per chunk and reused by every Euler step."""

    tokens: torch.Tensor | None  # projected Z_t (+ position embedding in concat mode)
    # True = attend, over the keys the action queries see: (B, L) context tokens (cross_attention) or
    # (B, H + L) [actions | context] (concat); None = attend to everything
    mask: torch.Tensor | None
    state: torch.Tensor  # normalised proprio (B, d_s)
    cond: torch.Tensor | None = None  # adaln: pooled-context + proprio part of the condition
    layer_kv: list | None = None  # prefix cache: per-layer (k, v) of the context stream


class ActionHead(nn.Module):
    def __init__(self, *, action_dim, state_dim, context_dim, chunk_size, hidden_size, depth, num_heads,
                 mlp_ratio=4.0, dropout=0.1, time_dim=32, max_len=512, conditioning="concat",
                 context_attends_actions=True):
        super().__init__()
        if conditioning not in CONDITIONING_MODES:
            raise ValueError(f"conditioning must be one of {CONDITIONING_MODES}, got {conditioning!r}")
        if hidden_size % num_heads:
            raise ValueError(f"hidden_size {hidden_size} is not divisible by num_heads {num_heads}")
        self.conditioning, self.chunk_size, self.time_dim = conditioning, chunk_size, time_dim
        self.context_attends_actions, self.max_len = context_attends_actions, max_len
        adaln = conditioning == "adaln"
        token_in = action_dim if adaln else action_dim + state_dim + time_dim
        self.action_encoder = nn.Linear(token_in, hidden_size)
        self.context_proj = nn.Linear(context_dim, hidden_size)
        self.pos_emb = nn.Parameter(torch.zeros(1, max_len, hidden_size))
        if adaln:
            self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size))
            self.state_proj = nn.Linear(state_dim, hidden_size)
            self.blocks = nn.ModuleList(AdaLNBlock(hidden_size, num_heads, mlp_ratio, dropout) for _ in range(depth))
            self.norm = nn.LayerNorm(hidden_size, elementwise_affine=False)
            self.final_modulation = nn.Linear(hidden_size, 2 * hidden_size)
        else:
            cross = conditioning == "cross_attention"
            self.blocks = nn.ModuleList(Block(hidden_size, num_heads, mlp_ratio, dropout, cross) for _ in range(depth))
            self.norm = nn.LayerNorm(hidden_size)
        self.action_decoder = nn.Linear(hidden_size, action_dim)
        self.gradient_checkpointing = False  # recompute block activations in backward: less memory, same math
        self._init_weights()

    def _run(self, block, *args, **kwargs):
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, *args, use_reentrant=False, **kwargs)
        return block(*args, **kwargs)

    def _init_weights(self):
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_emb, std=0.02)
        if self.conditioning == "adaln":  # after xavier: the upstream bug was doing it the other way round
            for m in [b.modulation for b in self.blocks] + [self.final_modulation]:
                nn.init.zeros_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def uses_prefix_cache(self) -> bool:
        return self.conditioning == "concat" and not self.context_attends_actions

    def encode_context(self, z: torch.Tensor, z_mask: torch.Tensor | None, state: torch.Tensor) -> Context:
        """Project Z_t (B, L, context_dim) once; z_mask (B, L) True for real tokens or None."""
        tokens = self.context_proj(z)
        if self.conditioning == "adaln":
            w = torch.ones(z.shape[:2], device=z.device, dtype=tokens.dtype) if z_mask is None else z_mask.to(tokens.dtype)
            pooled = (tokens * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0)
            return Context(None, None, state, cond=pooled + self.state_proj(state))
        if self.conditioning == "cross_attention":
            return Context(tokens, z_mask, state)
        n = self.chunk_size + tokens.shape[1]
        if n > self.max_len:
            raise ValueError(f"action head sequence of {n} tokens (chunk {self.chunk_size} + {tokens.shape[1]} VLM "
                             f"tokens) exceeds max_len {self.max_len}: use fewer/smaller views or raise head_max_len")
        tokens = tokens + self.pos_emb[:, self.chunk_size:n]
        key_mask = None if z_mask is None else torch.cat([z_mask.new_ones(z.shape[0], self.chunk_size), z_mask], 1)
        ctx = Context(tokens, key_mask, state)
        if self.uses_prefix_cache:  # context stream never sees the actions: run it through the blocks once
            ctx.layer_kv, h = [], tokens
            for blk in self.blocks:
                h, kv = self._run(blk, h, key_mask=z_mask)
                ctx.layer_kv.append(kv)
        return ctx

    def velocity(self, ctx: Context, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Predicted velocity (B, H, d_a) for noised chunk x_t (B, H, d_a) at flow time t (B,)."""
        b, h, _ = x_t.shape
        temb = time_embedding(t, self.time_dim).to(x_t.dtype)
        if self.conditioning == "adaln":
            cond = ctx.cond + self.time_mlp(temb)
            x = self.action_encoder(x_t) + self.pos_emb[:, :h]
            for blk in self.blocks:
                x = self._run(blk, x, cond)
            shift, scale = self.final_modulation(F.silu(cond))[:, None].chunk(2, dim=-1)
            return self.action_decoder(self.norm(x) * (1 + scale) + shift)
        per_token = torch.cat([x_t, ctx.state[:, None].expand(b, h, -1).to(x_t.dtype),
                               temb[:, None].expand(b, h, -1)], dim=-1)
        x = self.action_encoder(per_token) + self.pos_emb[:, :h]
        if self.conditioning == "cross_attention":
            for blk in self.blocks:
                x = self._run(blk, x, context=ctx.tokens, context_mask=ctx.mask)[0]
        elif self.uses_prefix_cache:
            for blk, kv in zip(self.blocks, ctx.layer_kv, strict=True):
                x = self._run(blk, x, key_mask=ctx.mask, extra_kv=kv)[0]
        else:
            x = torch.cat([x, ctx.tokens], dim=1)
            for blk in self.blocks:
                x = self._run(blk, x, key_mask=ctx.mask)[0]
            x = x[:, :h]
        return self.action_decoder(self.norm(x))
