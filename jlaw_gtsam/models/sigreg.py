"""SIGReg: the Epps–Pulley test of random 1-D projections of a batch of embeddings against N(0, 1).

For embeddings ``z`` (N, D), draw M random unit directions ``u_m`` and project,
``p_nm = <z_n, u_m>``. For each projection the Epps–Pulley statistic is

    EP_m = N * integral_{-T}^{T} |phi_N(t) - exp(-t^2 / 2)|^2 w(t) dt,
    phi_N(t) = (1/N) sum_n exp(i t p_nm),   w(t) = exp(-t^2 / 2),

the weighted squared distance between the empirical characteristic function
of the projections and that of N(0, 1). The integrand is even in t, so it is
integrated on [0, T] with the trapezoid rule over ``knots`` points (17 on
[0, 3] in LeWM) and doubled. SIGReg is the mean of EP_m over the projections
(and over any leading axes, e.g. time steps: each one is tested on its own).

Reading the number: for N i.i.d. N(0, 1) samples E[EP] = integral of
(1 - exp(-t^2)) w(t) dt ~ 1.05 whatever N is; for a collapsed batch (all
embeddings equal: ~0.4 N at zero; a rank-1 batch, whose projections are
nearly constant; a wrong scale) it grows like N. It is differentiable everywhere (cosines and sines), so it
regularises an encoder towards isotropic Gaussian embeddings without
negative pairs.
"""

from __future__ import annotations

import torch
from torch import nn

from jlaw_gtsam.core.errors import JlawError


def quadrature(
    knots: int = 17, t_max: float = 3.0, dtype=torch.float32, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Knots t (K,), the Gaussian target phi(t) = exp(-t^2/2), and weights (K,) = trapezoid x 2 (symmetry) x w(t)."""
    if knots < 2 or t_max <= 0:
        raise JlawError(f"SIGReg needs knots >= 2 and t_max > 0, got {knots} and {t_max}")
    t = torch.linspace(0.0, float(t_max), int(knots), dtype=dtype, device=device)
    dt = float(t_max) / (knots - 1)
    trap = torch.full((knots,), dt, dtype=dtype, device=device)
    trap[0] = trap[-1] = dt / 2
    target = torch.exp(-0.5 * t * t)
    weights = 2.0 * trap * target
    return t, target, weights


def random_directions(
    dim: int, num: int, generator: torch.Generator | None = None, dtype=torch.float32, device=None
) -> torch.Tensor:
    """(dim, num) matrix of unit-norm columns, uniformly distributed on the sphere."""
    where = "cpu" if generator is not None else device  # a CPU generator draws on the CPU
    g = torch.randn(dim, num, generator=generator, dtype=torch.float32, device=where)
    g = g.to(device=device, dtype=dtype)
    return g / g.norm(dim=0, keepdim=True).clamp_min(1e-12)


def epps_pulley(projections: torch.Tensor, knots: int = 17, t_max: float = 3.0) -> torch.Tensor:
    """Per-projection statistic: projections (..., N, M) -> (..., M), scaled by N."""
    if projections.ndim < 2:
        raise JlawError(f"projections must have shape (..., N, M), got {tuple(projections.shape)}")
    n = projections.shape[-2]
    t, target, weights = quadrature(knots, t_max, projections.dtype, projections.device)
    x = projections.unsqueeze(-1) * t  # (..., N, M, K)
    re = torch.cos(x).mean(dim=-3) - target  # (..., M, K)
    im = torch.sin(x).mean(dim=-3)
    return (re * re + im * im) @ weights * n


def sigreg(
    z: torch.Tensor,
    num_projections: int = 1024,
    knots: int = 17,
    t_max: float = 3.0,
    generator: torch.Generator | None = None,
    directions: torch.Tensor | None = None,
) -> torch.Tensor:
    """SIGReg of embeddings z (..., N, D): mean Epps–Pulley statistic of M random unit projections.

    Fresh directions are drawn on every call (from ``generator`` if given);
    pass ``directions`` (D, M) to fix them. Leading axes are tested separately
    and averaged.
    """
    if not isinstance(z, torch.Tensor) or z.ndim < 2:
        raise JlawError(f"SIGReg takes embeddings of shape (..., N, D), got {getattr(z, 'shape', type(z).__name__)}")
    if z.shape[-2] < 2:
        raise JlawError(f"SIGReg needs a batch of at least 2 embeddings, got {z.shape[-2]}")
    if directions is None:
        directions = random_directions(z.shape[-1], int(num_projections), generator, z.dtype, z.device)
    elif directions.shape[0] != z.shape[-1]:
        raise JlawError(f"directions have shape {tuple(directions.shape)}, expected ({z.shape[-1]}, M)")
    return epps_pulley(z @ directions.to(z), knots, t_max).mean()


class SIGReg(nn.Module):
    """Module form of :func:`sigreg` (fresh random directions per call)."""

    def __init__(self, num_projections: int = 1024, knots: int = 17, t_max: float = 3.0):
        super().__init__()
        quadrature(knots, t_max)  # validates
        self.num_projections, self.knots, self.t_max = int(num_projections), int(knots), float(t_max)

    def forward(self, z: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return sigreg(z, self.num_projections, self.knots, self.t_max, generator)


__all__ = ["sigreg", "SIGReg", "epps_pulley", "quadrature", "random_directions"]
