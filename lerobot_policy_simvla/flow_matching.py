"""Flow matching as in SimVLA §3.1 (the π0 convention): t = 1 is noise, t = 0 is data.

    x_t = t·ε + (1 − t)·x,   target velocity u = ε − x,   so   x = x_t − t·u.

Training regresses v_θ(x_t, o_t, t) onto u; inference integrates dx/dt = v from t = 1 to t = 0 with a
few Euler steps: `SimVLA.sample_actions`'s own loop, or LeRobot's `euler_integrate` (the same steps, bit for
bit, with its real-time-chunking hook) under Real-Time Chunking.
"""

import torch


def sample_time(
    batch_size: int,
    *,
    alpha: float = 1.5,
    t_min: float = 0.001,
    device=None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """t ~ Beta(alpha, 1)·(1 − t_min) + t_min, biased towards the noise end (the authors' sampler, from π0).

    Beta(a, 1) has CDF u^a, so inverse-CDF sampling u^(1/a) is exact and accepts a generator (LeRobot's
    `sample_time_beta` draws through torch.distributions.Beta: same distribution, other samples).
    """
    u = torch.rand(batch_size, device=device, generator=generator)
    return u.pow(1.0 / alpha) * (1.0 - t_min) + t_min


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = t·ε + (1 − t)·x, with t of shape (B,) broadcast over the chunk."""
    t = t.view(-1, *([1] * (actions.dim() - 1)))
    return t * noise + (1.0 - t) * actions


def target_velocity(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = ε − x, the constant velocity of the straight path from data to noise."""
    return noise - actions


def masked_mse(
    pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor | None, reduction: str = "mean"
) -> torch.Tensor:
    """MSE over valid chunk steps. pred/target (B, H, D); is_pad (B, H) marks steps past the episode end.

    reduction="mean" averages over every valid element; "none" returns one loss per sample (B,).
    """
    err = (pred.float() - target.float()).pow(2)
    valid = torch.ones(err.shape[:2], device=err.device) if is_pad is None else (~is_pad.bool()).float()
    valid = valid.unsqueeze(-1).expand_as(err)
    if reduction == "mean":
        return (err * valid).sum() / valid.sum().clamp_min(1.0)
    if reduction == "none":
        return (err * valid).flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1.0)
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
