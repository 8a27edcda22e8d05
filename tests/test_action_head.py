import pytest
import torch
from conftest import tiny_head

from lerobot_policy_simvla.action_head import ActionHead

DIMS = dict(action_dim=7, state_dim=8, context_dim=960, chunk_size=10)


@pytest.mark.parametrize("size,expected", [((768, 12, 12), 86_229_511), ((1024, 24, 16), 303_876_103)])
def test_concat_head_parameter_counts_match_the_paper_heads(size, expected):
    with torch.device("meta"):
        head = ActionHead(**DIMS, hidden_size=size[0], depth=size[1], num_heads=size[2])
    assert sum(p.numel() for p in head.parameters()) == expected


def inputs(b=2, length=12):
    g = torch.Generator().manual_seed(0)
    z = torch.randn(b, length, 24, generator=g)
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[1, 8:] = False  # sample 1 has 4 padded context tokens
    return (
        z,
        mask,
        torch.randn(b, 8, generator=g),
        torch.randn(b, 10, 7, generator=g),
        torch.rand(b, generator=g),
    )


@pytest.mark.parametrize("conditioning", ["concat", "cross_attention", "adaln"])
def test_each_mode_outputs_a_velocity_and_ignores_padded_context(conditioning):
    head = tiny_head(conditioning)
    if conditioning == "adaln":  # zero-init makes a fresh adaln head ignore its condition: act as if trained
        for m in [b.modulation for b in head.blocks] + [head.final_modulation]:
            torch.nn.init.normal_(m.weight, std=0.1)
    z, mask, state, x_t, t = inputs()
    v = head.velocity(head.observe(z, mask, state), x_t, t)
    assert v.shape == (2, 10, 7)
    z2 = z.clone()
    z2[1, 8:] = 1e3  # garbage in padded slots must not leak
    assert torch.allclose(head.velocity(head.observe(z2, mask, state), x_t, t), v, atol=1e-5)
    z3 = z.clone()
    z3[1, :8] += 1.0  # but real tokens must matter
    assert not torch.allclose(head.velocity(head.observe(z3, mask, state), x_t, t)[1], v[1], atol=1e-4)


def test_without_mask_padded_tokens_do_influence_the_output():
    """The authors' unmasked layout (mask_padding=False) lets padding leak: the fix is observable."""
    head = tiny_head()
    z, _, state, x_t, t = inputs()
    v = head.velocity(head.observe(z, None, state), x_t, t)
    z2 = z.clone()
    z2[1, 8:] = 10.0
    assert not torch.allclose(head.velocity(head.observe(z2, None, state), x_t, t)[1], v[1], atol=1e-4)


def test_adaln_zero_init_is_applied():
    head = tiny_head("adaln")
    for blk in head.blocks:
        assert torch.count_nonzero(blk.modulation.weight) == 0
    x = torch.randn(2, 10, 32)
    assert torch.equal(head.blocks[0](x, torch.randn(2, 32)), x)  # gates are 0: every block is the identity


def test_sequence_longer_than_position_table_is_refused():
    head = ActionHead(
        action_dim=7,
        state_dim=8,
        context_dim=24,
        chunk_size=10,
        hidden_size=32,
        depth=1,
        num_heads=4,
        max_len=16,
    )
    with pytest.raises(ValueError, match="max_len"):
        head.observe(torch.randn(1, 12, 24), None, torch.randn(1, 8))


def test_invalid_head_shapes_are_refused_by_the_config():
    from lerobot_policy_simvla import SimVLAConfig

    with pytest.raises(ValueError, match="divisible"):
        SimVLAConfig(head_hidden_size=30, head_num_heads=4)
    with pytest.raises(ValueError, match="conditioning"):
        SimVLAConfig(conditioning="film")


def test_adaln_condition_pools_the_valid_context_tokens():
    """AdaLN's condition: the mean of the projected context over valid tokens (all of them without a mask),
    plus the projected proprio."""
    head = tiny_head("adaln")
    z, state = torch.randn(2, 6, 24), torch.randn(2, 8)
    one_valid = torch.zeros(2, 6, dtype=torch.bool)
    one_valid[:, 2] = True
    with torch.no_grad():
        tokens, proprio = head.context_proj(z), head.state_proj(state)
        unmasked = head.observe(z, None, state).cond
        assert torch.allclose(unmasked, tokens.mean(1) + proprio, atol=1e-6)
        assert torch.equal(head.observe(z, torch.ones(2, 6, dtype=torch.bool), state).cond, unmasked)
        assert torch.allclose(head.observe(z, one_valid, state).cond, tokens[:, 2] + proprio, atol=1e-6)


def test_attention_dropout_applies_in_training_only():
    from lerobot_policy_simvla.action_head import Attention

    torch.manual_seed(0)
    attn, x = Attention(32, 4, dropout=0.5), torch.randn(2, 6, 32)
    with torch.no_grad():
        assert not torch.equal(attn.train()(x), attn(x))  # a fresh dropout mask per call
        assert torch.equal(attn.eval()(x), attn(x))


def test_the_sequence_may_fill_max_len_exactly():
    """chunk_size + VLM tokens = max_len fits the position embedding; one token more is an error."""
    head = tiny_head(max_len=16)  # chunk 10 + 6 context tokens
    with torch.no_grad():
        head.observe(torch.randn(1, 6, 24), None, torch.randn(1, 8))
        with pytest.raises(ValueError, match="exceeds max_len 16"):
            head.observe(torch.randn(1, 7, 24), None, torch.randn(1, 8))


def test_position_embedding_starts_at_the_authors_scale():
    """pos_emb ~ N(0, 0.02) (the authors' init; xavier for the Linear layers)."""
    std = tiny_head().pos_emb.std().item()  # 512 × 32 samples: the estimate is within ±2 %
    assert 0.019 < std < 0.021, std
