import pytest
import torch
from conftest import make_batch, make_config

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla import flow_matching as fm
from lerobot_policy_simvla.action_head import time_embedding


def test_interpolation_endpoints_and_target():
    x, eps = torch.randn(4, 10, 7), torch.randn(4, 10, 7)
    assert torch.allclose(fm.interpolate(x, eps, torch.zeros(4)), x)
    assert torch.allclose(fm.interpolate(x, eps, torch.ones(4)), eps)
    t = torch.rand(4)
    x_t, u = fm.interpolate(x, eps, t), fm.target_velocity(x, eps)
    assert torch.allclose(u, eps - x)
    assert torch.allclose(
        x_t - t.view(-1, 1, 1) * u, x, atol=1e-6
    )  # data recovered from x_t and the velocity


@pytest.mark.parametrize("steps", [1, 3, 10])
def test_euler_integrates_a_constant_field_exactly(tiny_smolvlm, steps):
    """SimVLA's own Euler loop (sample_actions, without RTC): `steps` calls at t = 1, …, 1/steps."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm, num_inference_steps=steps)).eval()
    x, eps = torch.randn(2, 10, 7), torch.randn(2, 10, 7)
    calls = []

    def velocity(ctx, x_t, t):
        calls.append(t.clone())
        return eps - x

    policy.model.step_velocity = velocity
    with torch.no_grad():
        out = policy.model.sample_actions(policy.prepare_inputs(make_batch()), eps.clone())
    assert torch.allclose(out, x, atol=1e-5)
    assert len(calls) == steps and all(c.shape == (2,) for c in calls)
    assert torch.allclose(torch.stack([c[0] for c in calls]), torch.linspace(1, 1 / steps, steps))


def test_time_sampling_is_beta_1_5_scaled_and_seedable():
    t = fm.sample_time(200_000, generator=torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    assert abs(t.mean().item() - (0.6 * 0.999 + 0.001)) < 0.005  # E[Beta(1.5, 1)] = 0.6
    assert abs((t < 0.5).float().mean().item() - 0.5**1.5) < 0.01  # CDF of Beta(a, 1) is u^a
    a = fm.sample_time(5, generator=torch.Generator().manual_seed(1))
    b = fm.sample_time(5, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)


def test_masked_mse_ignores_padded_steps():
    pred, target = torch.randn(3, 10, 7), torch.randn(3, 10, 7)
    is_pad = torch.zeros(3, 10, dtype=torch.bool)
    is_pad[0, 6:] = True
    loss = fm.masked_mse(pred, target, is_pad)
    pred2 = pred.clone()
    pred2[0, 6:] += 100.0
    assert torch.allclose(fm.masked_mse(pred2, target, is_pad), loss)
    valid = ~is_pad
    assert torch.allclose(loss, ((pred - target) ** 2)[valid].mean())
    per_sample = fm.masked_mse(pred, target, is_pad, reduction="none")
    assert per_sample.shape == (3,)
    assert torch.allclose(per_sample[0], ((pred[0, :6] - target[0, :6]) ** 2).mean())
    with pytest.raises(ValueError, match="reduction"):
        fm.masked_mse(pred, target, is_pad, reduction="sum")


def test_time_embedding_frequencies():
    t = torch.tensor([0.0, 0.5])
    emb = time_embedding(t, 32)
    assert emb.shape == (2, 32)
    assert torch.allclose(emb[0, :16], torch.ones(16)) and torch.allclose(emb[0, 16:], torch.zeros(16))
    freqs = 100.0 ** (-torch.arange(16) / 16)
    assert torch.allclose(emb[1], torch.cat([(0.5 * freqs).cos(), (0.5 * freqs).sin()]))


def test_time_sampler_has_the_distribution_of_lerobots_beta_sampler():
    """Ours draws by inverse CDF (seedable by a generator); LeRobot's through torch.distributions.Beta.
    Same distribution: the deciles agree to sampling precision."""
    from lerobot.policies.common.flow_matching import sample_time_beta

    torch.manual_seed(0)
    ours = fm.sample_time(200_000, alpha=1.5, t_min=0.001)
    theirs = sample_time_beta(200_000, "cpu", alpha=1.5, beta=1.0, scale=0.999, offset=0.001)
    q = torch.linspace(0.1, 0.9, 9)
    assert torch.allclose(torch.quantile(ours, q), torch.quantile(theirs, q), atol=0.006)


def test_masked_mse_without_a_mask_and_with_a_single_valid_step():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 4, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    assert torch.allclose(fm.masked_mse(pred, target, None), ((pred - target) ** 2).mean())
    assert torch.allclose(
        fm.masked_mse(pred, target, None, reduction="none"), ((pred - target) ** 2).mean((1, 2))
    )
    one_valid = torch.ones(2, 4, dtype=torch.bool)
    one_valid[0, 2] = False  # a single valid element in the whole batch (1-d actions)
    pred, target = pred[..., :1], target[..., :1]
    expected = ((pred[0, 2] - target[0, 2]) ** 2).mean()
    assert torch.allclose(fm.masked_mse(pred, target, one_valid), expected)
    per_sample = fm.masked_mse(pred, target, one_valid, reduction="none")
    assert torch.allclose(per_sample[0], expected) and per_sample[1] == 0  # all padded: 0, not NaN
