"""Volume rendering quadrature (NeRF, Mildenhall et al. 2020, Eq. 3), with named numerical guards.

Notation (per ray, samples ``i = 1..N`` sorted along the ray):
    ``t_i``      sample position: distance along a *unit* ray direction (``ray_t``), scene units;
    ``[s_i, e_i]`` the interval sample ``i`` stands for; intervals tile ``[t_n, t_f]`` exactly:
                 ``s_1 = t_n``, ``e_N = t_f``, inner boundaries at midpoints between samples;
    ``delta_i = e_i - s_i``  interval length;
    ``sigma_i``  volume density (1 / length) at ``t_i``;
    ``tau_i = sigma_i delta_i``  optical depth of interval ``i``;
    ``alpha_i = 1 - exp(-tau_i)``  opacity of interval ``i``;
    ``T_i = exp(-sum_{j<i} tau_j)``  transmittance up to interval ``i``;
    ``w_i = T_i alpha_i``  weight; ``C = sum_i w_i c_i`` (Eq. 3), opacity ``A = sum_i w_i = 1 - T_{N+1}``.

The paper's reference code sets the last ``delta`` to 1e10, which lets the last sample absorb all
remaining transmittance and makes compositing over a background impossible; ending the last
interval at ``t_f`` keeps ``A < 1`` for rays that see nothing, and a homogeneous medium transmits
exactly ``exp(-sigma (t_f - t_n))`` for any number of samples.

Guards: densities are clamped to ``[0, SIGMA_MAX]`` and interval lengths to ``>= 0`` before they
multiply (``inf * 0`` would be NaN); ``alpha`` uses ``-expm1(-tau)`` (accurate for tiny ``tau``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

SIGMA_MAX = 1e10  # densities above this are treated as this (opaque at any interval > 1e-9)
EPS = 1e-10


def safe_div(num: Tensor, den: Tensor, eps: float = EPS) -> Tensor:
    """``num / den`` where ``|den| > eps``, else 0; value and gradient never NaN."""
    ok = den.abs() > eps
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def optical_depth(sigma: Tensor, delta: Tensor) -> Tensor:
    """``tau = sigma * delta`` with sigma clamped to [0, SIGMA_MAX] and delta to >= 0 (NaN-free)."""
    sigma = torch.nan_to_num(sigma, nan=0.0, posinf=SIGMA_MAX).clamp(0.0, SIGMA_MAX)
    delta = delta.clamp_min(0.0)
    return sigma * delta


def intervals_from_samples(t: Tensor, near: Tensor, far: Tensor) -> tuple[Tensor, Tensor]:
    """Interval boundaries ``(starts, ends)`` tiling ``[near, far]`` around sorted samples.

    Args:
        t: ``[..., N]`` sorted sample positions in ``[near, far]``.
        near, far: ``[..., 1]``.
    Returns:
        ``starts, ends``: ``[..., N]`` each; ``starts[..., 0] = near``, ``ends[..., -1] = far``.
    """
    mid = 0.5 * (t[..., 1:] + t[..., :-1])
    starts = torch.cat([near, mid], -1)
    ends = torch.cat([mid, far], -1)
    return starts, ends


class Weights(NamedTuple):
    weights: Tensor  # [..., N] w_i = T_i alpha_i, in [0, 1], sum <= 1
    transmittance: Tensor  # [..., N] T_i (before interval i)
    alpha: Tensor  # [..., N]


def weights_from_alpha(alpha: Tensor) -> Weights:
    """``w_i = alpha_i prod_{j<i} (1 - alpha_j)``, the product taken in log space for stability."""
    alpha = alpha.clamp(0.0, 1.0)
    log_1m = torch.log1p(-alpha.clamp(max=1.0 - 1e-7))
    excl = torch.cumsum(log_1m, -1) - log_1m
    trans = torch.exp(excl)
    # Fully opaque samples (alpha == 1) stop everything behind them exactly.
    opaque = (alpha >= 1.0).to(alpha.dtype)
    blocked = (torch.cumsum(opaque, -1) - opaque) > 0
    trans = torch.where(blocked, torch.zeros_like(trans), trans)
    return Weights(trans * alpha, trans, alpha)


def weights_from_density(sigma: Tensor, starts: Tensor, ends: Tensor) -> Weights:
    """Quadrature weights from densities over intervals (Eq. 3).

    Args:
        sigma: ``[..., N]`` densities (any real; guarded).
        starts, ends: ``[..., N]`` interval boundaries along the ray.
    Example:
        >>> s = torch.tensor([[0.0, 1.0, 1.0]]); a = torch.tensor([[0., 1, 2]]); b = torch.tensor([[1., 2, 3]])
        >>> weights_from_density(s, a, b).weights  # transmittance: [1.0, 1.0, 0.368]
        tensor([[0.0000, 0.6321, 0.2325]])
    """
    tau = optical_depth(sigma, ends - starts)
    excl = torch.cumsum(tau, -1) - tau  # sum_{j<i} tau_j
    trans = torch.exp(-excl)
    alpha = -torch.expm1(-tau)
    return Weights(trans * alpha, trans, alpha)


class Composite(NamedTuple):
    rgb: Tensor  # [..., 3] composited over the background
    opacity: Tensor  # [..., 1] A = sum w
    depth: Tensor  # [..., 1] expected ray_t of the visible surface: sum(w t) / A (0 where A == 0)
    depth_unnormalised: Tensor  # [..., 1] sum(w t) (the paper's depth map)


def composite(weights: Tensor, rgb: Tensor, t: Tensor, background: Tensor | None) -> Composite:
    """Composite per-sample colours and depths.

    Args:
        weights: ``[..., N]``; rgb: ``[..., N, 3]``; t: ``[..., N]``;
        background: ``[3]`` or ``[..., 3]`` linear colour behind the volume, or None (black).
    The background rule ``C + (1 - A) * bg`` is the one used in training, rendering and evaluation.
    """
    acc = weights.sum(-1, keepdim=True)
    color = (weights[..., None] * rgb).sum(-2)
    if background is not None:
        color = color + (1.0 - acc) * background
    d_un = (weights * t).sum(-1, keepdim=True)
    return Composite(color, acc, safe_div(d_un, acc, 1e-6), d_un)
