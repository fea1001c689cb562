"""Conical frustums along a ray as Gaussians (mip-NeRF, Barron et al. 2021, Sec. 3.1, Eq. 7-8).

Notation (one ray ``o + t d``, ``t`` = ``ray_t`` along ``d``; any units, the same for all):
    ``[t0, t1]``  the interval a sample stands for (``nerf.components.volume``: ``[s_i, e_i]``);
    ``r``         the cone's radius per unit ``t`` (``RayBatch.radii``): radius ``r t`` at ``t``;
    ``t_mu = (t0 + t1) / 2``, ``t_delta = (t1 - t0) / 2``  the interval's centre and half-width;
    ``mu_t = t_mu + 2 t_mu t_delta^2 / (3 t_mu^2 + t_delta^2)``  mean ``t`` of the frustum's volume;
    ``sigma_t^2 = t_delta^2 / 3 - (4/15) t_delta^4 (12 t_mu^2 - t_delta^2)
                  / (3 t_mu^2 + t_delta^2)^2``  its variance along the ray;
    ``sigma_r^2 = r^2 (t_mu^2 / 4 + (5/12) t_delta^2 - (4/15) t_delta^4 / (3 t_mu^2 + t_delta^2))``
                  its variance along each axis perpendicular to the ray;
    mean ``o + mu_t d``; covariance ``sigma_t^2 d d^T + sigma_r^2 (I - d d^T / |d|^2)``, of which
    only the diagonal is kept (Eq. 16, what the integrated positional encoding needs).

Stability: with ``q = t_delta^2 / (3 t_mu^2 + t_delta^2)`` in ``[0, 1]`` the terms are
``mu_t = t_mu + 2 t_mu q``, ``sigma_t^2 = t_delta^2 / 3 - (4/15) q^2 (12 t_mu^2 - t_delta^2)`` and
``sigma_r^2 = r^2 (t_mu^2 / 4 + (5/12) t_delta^2 - (4/15) t_delta^2 q)``: the one division is
``q``'s, taken on ``(t_mu, t_delta)`` divided by their larger magnitude, so it is exact at any scale
(1e-30 as 1e18) and defined as 0 for the point ``t0 = t1 = 0`` (:func:`frustum_shape_ratio`).
A zero-width interval (``t0 = t1 = t``) is the disc of radius ``r t``: ``sigma_t^2 = 0``,
``sigma_r^2 = r^2 t^2 / 4``.
Entry points: :func:`conical_frustum_gaussian`, :class:`FrustumGaussian`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class FrustumGaussian(NamedTuple):
    mean: Tensor  # [..., 3] mu_t d: the mean's offset from the ray origin (add o for the point)
    var: Tensor  # [..., 3] the diagonal of the covariance, >= 0


def frustum_shape_ratio(t_mu: Tensor, t_delta: Tensor) -> Tensor:
    """``q = t_delta^2 / (3 t_mu^2 + t_delta^2)`` in ``[0, 1]``, scale-free; 0 where both are 0.

    Both are divided by ``m = max(|t_mu|, |t_delta|)`` first, after which the denominator is at
    least 1 (or 0 where ``m = 0``, then replaced by 1): no overflow, underflow or division by zero;
    value and gradient never NaN.
    """
    m = torch.maximum(t_mu.abs(), t_delta.abs())
    m = torch.where(m > 0, m, torch.ones_like(m))
    a, b = t_mu / m, t_delta / m
    return b * b / (3 * a * a + b * b).clamp_min(1.0)


def conical_frustum_gaussian(d: Tensor, t0: Tensor, t1: Tensor, radii: Tensor) -> FrustumGaussian:
    """Mean and diagonal covariance of the Gaussian fit to the cone's frustum between ``t0, t1``.

    Eq. 7-8 of mip-NeRF in the stable form of the module docstring.

    Args:
        d: ``[..., 3]`` ray directions (unit or not: ``t`` is measured along ``d``).
        t0, t1: ``[...]`` the interval's ends, ``0 <= t0 <= t1``.
        radii: ``[...]`` (or broadcastable) the cone's radius per unit ``t``; 0 for a ray without
            a footprint (the variance is then along the ray only).
    Returns:
        :class:`FrustumGaussian` with ``mean`` ``[..., 3]`` (offset from the origin) and ``var``
        ``[..., 3]``; variances are clamped at 0 against rounding.

    >>> g = conical_frustum_gaussian(torch.tensor([0.0, 0.0, 1.0]), torch.tensor(2.0),
    ...                              torch.tensor(2.0), torch.tensor(0.1))
    >>> [round(v, 4) for v in g.var.tolist()]  # a disc of radius 0.2: per-axis variance 0.2^2 / 4
    [0.01, 0.01, 0.0]
    """
    t_mu = (t0 + t1) / 2  # [...]
    t_delta = (t1 - t0) / 2  # [...]
    q = frustum_shape_ratio(t_mu, t_delta)  # [...]
    mu_t = t_mu + 2 * t_mu * q
    t_var = (t_delta**2 / 3 - (4 / 15) * q**2 * (12 * t_mu**2 - t_delta**2)).clamp_min(0.0)
    r_var = radii**2 * (t_mu**2 / 4 + (5 / 12) * t_delta**2 - (4 / 15) * t_delta**2 * q)
    r_var = r_var.clamp_min(0.0)
    dd = d * d  # [..., 3]
    norm2 = dd.sum(-1, keepdim=True)  # [..., 1]
    along = dd / torch.where(norm2 > 0, norm2, torch.ones_like(norm2))  # [..., 3] d_k^2 / |d|^2
    var = t_var[..., None] * dd + r_var[..., None] * (1 - along)  # [..., 3]
    return FrustumGaussian(mu_t[..., None] * d, var)
