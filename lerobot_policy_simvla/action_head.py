"""The SimVLA action transformer v_θ (paper §3.2): a vanilla pre-LN transformer that maps
(VLM tokens Z_t, proprio s_t, flow time t, noised chunk x_t) to a flow-matching velocity.

Three ways to inject the condition (Table 6, "Condition injection"):
  concat           [action tokens | projected Z_t] in one self-attention sequence (default; the authors');
  cross_attention  action tokens self-attend, then cross-attend to projected Z_t;
  adaln            DiT blocks modulated by time + pooled Z_t + proprio (zero-init kept, unlike the authors').

`observe` does everything that depends only on the observation, once per chunk;
`velocity` is what each Euler step calls.
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

# torch >= 2.8: the compiled sample_actions compiles the velocity once and reuses it for every Euler step.
# torch 2.7 lacks it: the velocity stays a plain method there, and torch.compile unrolls the Euler steps (the
# same actions, a longer compile).
nested_compile_region = getattr(torch.compiler, "nested_compile_region", lambda fn: fn)


def time_embedding(t: torch.Tensor, dim: int, max_period: float = 100.0) -> torch.Tensor:
    """Sinusoid of the raw flow time t (B,) in [0, 1] → (B, dim): [cos(t·f_k), sin(t·f_k)],
    f_k = max_period^(−k/(dim/2)) (the authors' embedding, cos first)."""
    half = dim // 2
    freqs = max_period ** (-torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = t.float()[:, None] * freqs[None]  # (B, half)
    return torch.cat([angles.cos(), angles.sin()], dim=-1)


def token_columns(action_dim: int, state_dim: int, time_dim: int, conditioning: str) -> list[tuple[str, int]]:
    """The action encoder's input columns, in order: each action token is [x_t | s_t | time embedding] (the
    authors' layout); AdaLN's is x_t alone (proprio and time enter its modulation)."""
    if conditioning == "adaln":
        return [("action", action_dim)]
    return [("action", action_dim), ("state", state_dim), ("time", time_dim)]


class Attention(nn.Module):
    """Multi-head attention on SDPA. Queries from x; keys/values from x, or from `context` (cross-attention),
    extended with `prefix_kv` when given (the context stream's keys/values of the prefix cache)."""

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

    def self_qkv(self, x: torch.Tensor) -> torch.Tensor:
        return self._heads(self.qkv(x), 3)  # (3, B, heads, S, head_dim)

    def attend(self, q, k, v, key_mask=None) -> torch.Tensor:
        """q (B, heads, S_q, hd), k/v (B, heads, S_k, hd), key_mask (B, S_k) True = attend → (B, S_q, dim)."""
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(out.transpose(1, 2).flatten(2))

    def forward(self, x, key_mask=None, context=None, prefix_kv=None):
        if self.cross:
            q = self._heads(self.q(x), 1)[0]
            k, v = self._heads(self.kv(context), 2)
        else:
            q, k, v = self.self_qkv(x)
        if prefix_kv is not None:
            k, v = torch.cat([k, prefix_kv[0]], dim=2), torch.cat([v, prefix_kv[1]], dim=2)
        return self.attend(q, k, v, key_mask)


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
            self.norm_cross, self.cross_attn = (
                nn.LayerNorm(dim),
                Attention(dim, num_heads, dropout, cross=True),
            )

    def forward(self, x, key_mask=None, prefix_kv=None, context=None, token_mask=None, prefix=False):
        """`prefix=True`: the prefix cache's context stream (`prefix_forward`), through the block's own call
        so that wrappers of the block (FSDP2's unsharding of its weights) apply to it too."""
        if prefix:
            return self.prefix_forward(x, key_mask)
        x = x + self.attn(self.norm1(x), key_mask=key_mask, prefix_kv=prefix_kv)
        if context is not None:
            x = x + self.cross_attn(self.norm_cross(x), key_mask=token_mask, context=context)
        return x + self.mlp(self.norm2(x))

    def prefix_forward(self, x, key_mask=None):
        """The context stream's forward when it never sees the actions; also returns this layer's (k, v),
        which the prefix cache keeps for every Euler step (as tensors of their own: views of one qkv
        output would alias each other inside the compiled velocity region)."""
        q, k, v = self.attn.self_qkv(self.norm1(x))
        x = x + self.attn.attend(q, k, v, key_mask)
        return x + self.mlp(self.norm2(x)), (k.contiguous(), v.contiguous())


class AdaLNBlock(nn.Module):
    """DiT block: LayerNorms without affine, shift/scale/gate from the condition vector, zero-initialised."""

    def __init__(self, dim, num_heads, mlp_ratio, dropout):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn, self.mlp = Attention(dim, num_heads, dropout), MLP(dim, mlp_ratio, dropout)
        self.modulation = nn.Linear(dim, 6 * dim)

    def forward(self, x, cond):
        shift_attn, scale_attn, gate_attn, shift_mlp, scale_mlp, gate_mlp = self.modulation(F.silu(cond))[
            :, None
        ].chunk(6, dim=-1)  # each (B, 1, dim)
        x = x + gate_attn * self.attn(self.norm1(x) * (1 + scale_attn) + shift_attn)
        return x + gate_mlp * self.mlp(self.norm2(x) * (1 + scale_mlp) + shift_mlp)


@dataclass
class ObservationContext:
    """What the head needs from one observation, computed once per chunk and reused by every Euler step."""

    tokens: torch.Tensor | None  # projected Z_t (B, L, hidden) (+ position embedding in concat mode)
    token_mask: torch.Tensor | None  # (B, L) True = a real context token; None = every token is real
    state: torch.Tensor  # normalised proprio (B, d_s)
    cond: torch.Tensor | None = None  # adaln: pooled-context + proprio part of the condition (B, hidden)
    prefix_kv: list | None = None  # prefix cache: per-layer (k, v) of the context stream


class ActionHead(nn.Module):
    def __init__(
        self,
        *,
        action_dim,
        state_dim,
        context_dim,
        chunk_size,
        hidden_size,
        depth,
        num_heads,
        mlp_ratio=4.0,
        dropout=0.1,
        time_dim=32,
        max_len=512,
        conditioning="concat",
        prefix_cache=False,
    ):
        super().__init__()
        self.conditioning, self.chunk_size, self.time_dim = conditioning, chunk_size, time_dim
        # The prefix cache (concat only): the context stream never sees the actions, so it runs through the
        # blocks once per chunk and each Euler step reuses its per-layer keys/values.
        self.prefix_cache, self.max_len = prefix_cache, max_len
        adaln = conditioning == "adaln"
        token_in = sum(n for _, n in token_columns(action_dim, state_dim, time_dim, conditioning))
        self.action_encoder = nn.Linear(token_in, hidden_size)
        self.context_proj = nn.Linear(context_dim, hidden_size)
        self.pos_emb = nn.Parameter(torch.zeros(1, max_len, hidden_size))
        if adaln:
            self.time_mlp = nn.Sequential(
                nn.Linear(time_dim, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size)
            )
            self.state_proj = nn.Linear(state_dim, hidden_size)
            self.blocks = nn.ModuleList(
                AdaLNBlock(hidden_size, num_heads, mlp_ratio, dropout) for _ in range(depth)
            )
            self.norm = nn.LayerNorm(hidden_size, elementwise_affine=False)
            self.final_modulation = nn.Linear(hidden_size, 2 * hidden_size)
        else:
            cross = conditioning == "cross_attention"
            self.blocks = nn.ModuleList(
                Block(hidden_size, num_heads, mlp_ratio, dropout, cross) for _ in range(depth)
            )
            self.norm = nn.LayerNorm(hidden_size)
        self.action_decoder = nn.Linear(hidden_size, action_dim)
        self.gradient_checkpointing = False  # recompute block activations in backward: less memory, same math
        self._init_weights()

    def _call_block(self, block, *args, **kwargs):
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, *args, use_reentrant=False, **kwargs)
        return block(*args, **kwargs)

    def _init_weights(self):
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_emb, std=0.02)
        if self.conditioning == "adaln":  # after xavier: the authors' bug was doing it the other way round
            for m in [b.modulation for b in self.blocks] + [self.final_modulation]:
                nn.init.zeros_(m.weight)
                nn.init.zeros_(m.bias)

    def observe(self, z, token_mask, state) -> ObservationContext:
        """Project Z_t (B, L, context_dim) once per chunk; token_mask (B, L) True for real tokens, or None."""
        tokens = self.context_proj(z)  # (B, L, hidden)
        if self.conditioning == "adaln":
            w = (
                torch.ones(z.shape[:2], device=z.device, dtype=tokens.dtype)
                if token_mask is None
                else token_mask.to(tokens.dtype)
            )
            pooled = (tokens * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0)  # (B, hidden)
            return ObservationContext(None, None, state, cond=pooled + self.state_proj(state))
        if self.conditioning == "cross_attention":
            return ObservationContext(tokens, token_mask, state)
        n = self.chunk_size + tokens.shape[1]
        if n > self.max_len:
            raise ValueError(
                f"action head sequence of {n} tokens (chunk {self.chunk_size} + {tokens.shape[1]} VLM "
                f"tokens) exceeds max_len {self.max_len}: use fewer/smaller views or raise head_max_len"
            )
        tokens = tokens + self.pos_emb[:, self.chunk_size : n]  # context positions follow the H actions
        ctx = ObservationContext(tokens, token_mask, state)
        if self.prefix_cache:  # the context stream once, keep its (k, v)
            ctx.prefix_kv, h = [], tokens
            for blk in self.blocks:
                h, kv = self._call_block(blk, h, key_mask=token_mask, prefix=True)
                ctx.prefix_kv.append(kv)
        return ctx

    @nested_compile_region
    def velocity(self, ctx: ObservationContext, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Predicted velocity (B, H, d_a) for noised chunk x_t (B, H, d_a) at flow time t (B,). In a compiled
        sample_actions, one region compiled once and reused by every Euler step, not unrolled 10 times."""
        b, h, _ = x_t.shape
        temb = time_embedding(t, self.time_dim).to(x_t.dtype)  # (B, time_dim)
        if self.conditioning == "adaln":
            cond = ctx.cond + self.time_mlp(temb)  # (B, hidden)
            x = self.action_encoder(x_t) + self.pos_emb[:, :h]
            for blk in self.blocks:
                x = self._call_block(blk, x, cond)
            shift, scale = self.final_modulation(F.silu(cond))[:, None].chunk(2, dim=-1)
            return self.action_decoder(self.norm(x) * (1 + scale) + shift)
        # proprio and time broadcast to every action token (token_columns): (B, H, d_a + d_s + time_dim)
        per_token = torch.cat(
            [x_t, ctx.state[:, None].expand(b, h, -1).to(x_t.dtype), temb[:, None].expand(b, h, -1)], dim=-1
        )
        x = self.action_encoder(per_token) + self.pos_emb[:, :h]  # (B, H, hidden)
        if self.conditioning == "cross_attention":
            for blk in self.blocks:
                x = self._call_block(blk, x, context=ctx.tokens, token_mask=ctx.token_mask)
            return self.action_decoder(self.norm(x))
        # concat: the action queries see [actions | context]; the actions are never masked
        mask = ctx.token_mask
        key_mask = None if mask is None else torch.cat([mask.new_ones(b, h), mask], dim=1)  # (B, H + L)
        if self.prefix_cache:
            for blk, kv in zip(self.blocks, ctx.prefix_kv, strict=True):
                x = self._call_block(blk, x, key_mask=key_mask, prefix_kv=kv)
        else:
            x = torch.cat([x, ctx.tokens], dim=1)  # (B, H + L, hidden)
            for blk in self.blocks:
                x = self._call_block(blk, x, key_mask=key_mask)
            x = x[:, :h]
        return self.action_decoder(self.norm(x))  # (B, H, d_a)
