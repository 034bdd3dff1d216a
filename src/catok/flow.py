"""Rectified-flow path, the conditional-annealing schedule and a stateless Euler solver.

One time convention for the whole package (as in the paper): t=0 is noise x_0, t=1 is data x_1,
x_t = (1 - t) x_0 + t x_1, velocity target x_1 - x_0, and kappa(t) = floor(t K) leading token
embeddings are masked (replaced by zeros) at time t.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def interpolate(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = (1 - t) x_0 + t x_1 with t of shape (B,) and x of shape (B, ...)."""
    t = t.reshape(-1, *([1] * (x1.dim() - 1)))
    return (1 - t) * x0 + t * x1


def target_velocity(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    return x1 - x0


def kappa(t: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """Number of masked leading tokens, floor(t K), clamped to [0, K]: (B,) float -> (B,) int64."""
    return torch.floor(t * num_tokens).long().clamp(0, num_tokens)


def annealing_mask(t: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """(B,) -> (B, K) bool, True where token k (0-indexed) is still active, i.e. k >= kappa(t)."""
    positions = torch.arange(num_tokens, device=t.device)
    return positions[None, :] >= kappa(t, num_tokens)[:, None]


def apply_token_mask(tokens: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Replace inactive token embeddings by exact zeros: tokens (B, K, W), active (B, K) bool."""
    return torch.where(active[..., None], tokens, torch.zeros((), dtype=tokens.dtype, device=tokens.device))


def euler_grid(num_steps: int) -> tuple[list[float], float]:
    """The times t_i = i dt (i < num_steps) at which ``euler`` evaluates the velocity, and dt."""
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    dt = 1.0 / num_steps
    return [i * dt for i in range(num_steps)], dt


def euler(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    num_steps: int,
) -> torch.Tensor:
    """Integrate dx/dt = v(x, t) from t=0 to t=1 with ``num_steps`` uniform Euler steps.

    ``velocity_fn(x, t)`` receives t as a (B,) tensor. The solver never sees the network.
    """
    times, dt = euler_grid(num_steps)
    x = x0
    for t_i in times:
        t = torch.full((x.shape[0],), t_i, dtype=x.dtype, device=x.device)
        x = x + dt * velocity_fn(x, t)
    return x
