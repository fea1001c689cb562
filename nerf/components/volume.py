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
    ``w_i = T_i alpha_i``  weight; ``C = sum_i w_i c_i`` (Eq. 3), opacity ``A = sum_i w_i``.
The last interval ends at ``t_f`` (docs/decisions.md#nerf-last-interval-ends-at-far): a ray that
sees nothing keeps ``A = 1 - T_{N+1} < 1``, and a homogeneous medium transmits exactly
``exp(-sigma (t_f - t_n))`` for any number of samples.

Packed samples (nerfacc's layout, for rays with different numbers of samples): one flat list
``i = 0..m-1`` sorted by ray, then along it; ``ray_ids [m]`` (int64, non-decreasing) names each
sample's ray among ``n_rays``, and a ray may have none. Per-ray sums are ``index_add`` over
``ray_ids``; the per-ray exclusive sum of ``tau`` is one flat float64 cumulative sum minus its value
at the ray's first sample (no padding). A ray marched in segments carries the optical depth of its
earlier segments in as ``tau_before``.

Guards, each in one named helper: :func:`optical_depth`, :func:`bounded_optical_depth`,
:func:`alpha_from_optical_depth`, :func:`safe_div`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

SIGMA_MAX = 1e10  # densities above this are treated as this (opaque at any interval > 1e-9)
# packed path: one interval's optical depth is capped here (alpha is 1.0 in any float above it),
# which bounds the flat float64 sum over all rays whose differences give each ray's transmittance
TAU_MAX = 1e4
EPS = 1e-10  # safe_div: denominators of smaller magnitude give 0
OPACITY_EPS = 1e-6  # a ray of less opacity shows no surface: its expected depth is reported as 0


def safe_div(num: Tensor, den: Tensor, eps: float = EPS) -> Tensor:
    """``num / den`` where ``|den| > eps``, else 0; value and gradient never NaN."""
    ok = den.abs() > eps
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def optical_depth(sigma: Tensor, delta: Tensor) -> Tensor:
    """``tau = sigma * delta`` with sigma clamped to [0, SIGMA_MAX] and delta to >= 0 (NaN-free).

    The clamps come before the product: ``inf * 0`` would be NaN.
    """
    sigma = torch.nan_to_num(sigma, nan=0.0, posinf=SIGMA_MAX).clamp(0.0, SIGMA_MAX)
    delta = delta.clamp_min(0.0)
    return sigma * delta


def bounded_optical_depth(sigma: Tensor, delta: Tensor) -> Tensor:
    """:func:`optical_depth` capped at ``TAU_MAX`` (the packed path sums it over all rays)."""
    return optical_depth(sigma, delta).clamp(max=TAU_MAX)


def alpha_from_optical_depth(tau: Tensor) -> Tensor:
    """``alpha = 1 - exp(-tau)`` as ``-expm1(-tau)``: accurate for tiny ``tau``, 1 for huge."""
    return -torch.expm1(-tau)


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


def weights_from_density(sigma: Tensor, starts: Tensor, ends: Tensor) -> Weights:
    """Quadrature weights from densities over intervals (Eq. 3).

    Args:
        sigma: ``[..., N]`` densities (any real; guarded).
        starts, ends: ``[..., N]`` interval boundaries along the ray.
    Example:
        >>> s = torch.tensor([[0.0, 1.0, 1.0]])
        >>> a, b = torch.tensor([[0.0, 1, 2]]), torch.tensor([[1.0, 2, 3]])
        >>> weights_from_density(s, a, b).weights  # transmittance: [1.0, 1.0, 0.368]
        tensor([[0.0000, 0.6321, 0.2325]])
    """
    tau = optical_depth(sigma, ends - starts)
    excl = torch.cumsum(tau, -1) - tau  # sum_{j<i} tau_j
    trans = torch.exp(-excl)
    alpha = alpha_from_optical_depth(tau)
    return Weights(trans * alpha, trans, alpha)


class Composite(NamedTuple):
    rgb: Tensor  # [..., 3] composited over the background
    opacity: Tensor  # [..., 1] A = sum w
    depth: Tensor  # [..., 1] expected ray_t of the visible surface: sum(w t) / A (0 where A == 0)
    depth_unnormalised: Tensor  # [..., 1] sum(w t) (the paper's depth map)


def composite_from_sums(
    color: Tensor, opacity: Tensor, depth_unnormalised: Tensor, background: Tensor | None
) -> Composite:
    """Per-ray sums -> :class:`Composite`: ``C + (1 - A) bg`` and ``depth = sum(w t) / A``.

    Args:
        color: ``[..., 3]`` ``sum_i w_i c_i``; opacity: ``[..., 1]`` ``A = sum_i w_i``;
        depth_unnormalised: ``[..., 1]`` ``sum_i w_i t_i``;
        background: ``[3]`` or ``[..., 3]`` linear colour behind the volume, or None (black).
    The background rule is the one used in training, rendering and evaluation; a ray with opacity
    below ``OPACITY_EPS`` has depth 0.
    """
    if background is not None:
        color = color + (1.0 - opacity) * background
    return Composite(
        color, opacity, safe_div(depth_unnormalised, opacity, OPACITY_EPS), depth_unnormalised
    )


def composite(weights: Tensor, rgb: Tensor, t: Tensor, background: Tensor | None) -> Composite:
    """Composite per-sample colours and depths of dense (equal-length) rays.

    Args:
        weights: ``[..., N]``; rgb: ``[..., N, 3]``; t: ``[..., N]``;
        background: ``[3]`` or ``[..., 3]`` linear colour behind the volume, or None (black).
    """
    acc = weights.sum(-1, keepdim=True)
    color = (weights[..., None] * rgb).sum(-2)
    d_un = (weights * t).sum(-1, keepdim=True)
    return composite_from_sums(color, acc, d_un, background)


# --------------------------------------------------------------------------------------------
# Packed samples (see the module docstring)


def first_sample_of_ray(ray_ids: Tensor) -> Tensor:
    """``[m]`` bool: True where sample ``i`` is the first of its ray (``ray_ids`` sorted)."""
    first = torch.ones_like(ray_ids, dtype=torch.bool)
    first[1:] = ray_ids[1:] != ray_ids[:-1]
    return first


def packed_exclusive_sum(x: Tensor, ray_ids: Tensor) -> Tensor:
    """``[m]`` float64 ``sum_{j<i, ray_j = ray_i} x_j`` for packed samples sorted by ray.

    A flat float64 cumulative sum minus its value at each ray's first sample.
    Example:
        >>> packed_exclusive_sum(torch.tensor([1.0, 2.0, 4.0, 8.0]), torch.tensor([0, 0, 2, 2]))
        tensor([0., 1., 0., 4.], dtype=torch.float64)
    """
    x64 = x.double()
    excl = torch.cumsum(x64, 0) - x64
    first = first_sample_of_ray(ray_ids)
    # [m] index of each sample's ray among the non-empty ones
    segment = torch.cumsum(first.long(), 0) - 1
    return excl - excl[first][segment]


def packed_transmittance(tau: Tensor, ray_ids: Tensor, tau_before: Tensor | None = None) -> Tensor:
    """``T_i = exp(-(tau_before[ray_i] + sum_{j<i, same ray} tau_j))`` for packed samples.

    Args:
        tau: ``[m]`` optical depths in ``[0, TAU_MAX]`` (:func:`bounded_optical_depth`).
        ray_ids: ``[m]`` int64, sorted.
        tau_before: ``[n_rays]`` optical depth in front of each ray's first sample here (None: 0).
    Returns:
        ``[m]`` in the dtype of ``tau`` (summed in float64).
    """
    excl = packed_exclusive_sum(tau, ray_ids)
    if tau_before is not None:
        excl = excl + tau_before.double()[ray_ids]
    return torch.exp(-excl).to(tau.dtype)


class PackedWeights(NamedTuple):
    weights: Tensor  # [m] w_i = T_i alpha_i
    transmittance: Tensor  # [m] T_i (before sample i, tau_before included)
    alpha: Tensor  # [m]
    # [m] tau_i as guarded; a ray's sum is what it carries into its next segment
    optical_depth: Tensor


def weights_from_density_packed(
    sigma: Tensor, delta: Tensor, ray_ids: Tensor, tau_before: Tensor | None = None
) -> PackedWeights:
    """Quadrature weights (Eq. 3) of packed samples: :func:`weights_from_density` without padding.

    Args:
        sigma: ``[m]`` densities (any real; guarded).
        delta: ``[m]`` interval lengths ``e_i - s_i`` (negative ones count as 0).
        ray_ids: ``[m]`` int64, non-decreasing.
        tau_before: ``[n_rays]`` optical depth in front of each ray's first sample (None: 0).
    Example:
        >>> sigma, ray_ids = torch.tensor([0.0, 1.0, 1.0, 2.0]), torch.tensor([0, 0, 0, 1])
        >>> w = weights_from_density_packed(sigma, torch.ones(4), ray_ids)
        >>> w.transmittance  # ray 0: [1.0, 1.0, 0.368]; ray 1 starts again at 1
        tensor([1.0000, 1.0000, 0.3679, 1.0000])
    """
    tau = bounded_optical_depth(sigma, delta)
    trans = packed_transmittance(tau, ray_ids, tau_before)
    alpha = alpha_from_optical_depth(tau)
    return PackedWeights(trans * alpha, trans, alpha, tau)


def accumulate_along_rays(
    weights: Tensor, ray_ids: Tensor, n_rays: int, values: Tensor | None = None
) -> Tensor:
    """Per-ray ``sum_i w_i v_i``: ``[n_rays, C]`` (``values [m, C]``), or ``[n_rays, 1]`` opacity
    ``sum_i w_i`` when ``values`` is None; rays without samples get 0."""
    src = weights[:, None] if values is None else weights[:, None] * values
    out = torch.zeros(n_rays, src.shape[-1], dtype=src.dtype, device=src.device)
    return out.index_add(0, ray_ids, src)


def composite_packed(
    weights: Tensor, rgb: Tensor, t: Tensor, ray_ids: Tensor, n_rays: int, background: Tensor | None
) -> Composite:
    """:func:`composite` for packed samples: ``weights, t [m]``, ``rgb [m, 3]`` -> per ray
    ``[n_rays, ...]``."""
    return composite_from_sums(
        accumulate_along_rays(weights, ray_ids, n_rays, rgb),
        accumulate_along_rays(weights, ray_ids, n_rays),
        accumulate_along_rays(weights, ray_ids, n_rays, t[:, None]),
        background,
    )


def distortion_loss_packed(
    weights: Tensor, s: Tensor, ds: Tensor, ray_ids: Tensor, n_rays: int
) -> Tensor:
    """mip-NeRF 360's distortion loss (Barron et al. 2022, Eq. 15) of packed samples: ``[n_rays]``.

    ``L = sum_{i,j} w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 ds_i``: small when a ray's weight sits in
    one short interval (a surface), large when it is spread along the ray (fog, floaters in front of
    the surface). The double sum in O(m) for samples sorted along each ray:
    ``sum_{i,j} w_i w_j |s_i - s_j| = 2 sum_i w_i (s_i W_i - S_i)``, with ``W_i = sum_{j<i} w_j``
    and ``S_i = sum_{j<i} w_j s_j`` (:func:`packed_exclusive_sum`).

    Args:
        weights: ``[m]`` ``w_i``.
        s: ``[m]`` interval midpoints, increasing within a ray (the stepping coordinate: ``t``, or a
            contracted model's ``u``).
        ds: ``[m]`` interval lengths in the same coordinate.
        ray_ids: ``[m]`` int64, non-decreasing.
        n_rays: rays in the batch (rays without samples get 0).
    Example:
        >>> # half the weight at s = 0, half at s = 1: 2 x 0.5 x 0.5 x 1 = 0.5
        >>> w, s = torch.tensor([0.5, 0.5]), torch.tensor([0.0, 1.0])
        >>> distortion_loss_packed(w, s, torch.zeros(2), torch.tensor([0, 0]), 1)
        tensor([0.5000])
    """
    w_before = packed_exclusive_sum(weights, ray_ids).to(weights.dtype)
    ws_before = packed_exclusive_sum(weights * s, ray_ids).to(weights.dtype)
    per_sample = 2.0 * weights * (s * w_before - ws_before) + weights.square() * ds / 3.0
    out = torch.zeros(n_rays, dtype=weights.dtype, device=weights.device)
    return out.index_add(0, ray_ids, per_sample)


def sparse_depth_loss_packed(
    weights: Tensor, t: Tensor, ray_ids: Tensor, depth: Tensor, std: Tensor, eps: float = 0.01
) -> Tensor:
    """``[n]`` how far each ray is from ending at a known depth: ``-log(eps + sum_i w_i g_i)`` with
    ``g_i = exp(-(t_i - D)^2 / (2 std^2))``, the ray's weight within about ``std`` of ``D`` (0
    when all of it is there). Weight in front of ``D`` (fog, floaters) is weight that cannot reach
    it, so the loss also clears the space before the point (the ray-termination prior of
    depth-supervised NeRF, Deng et al. 2022, in a form that needs no interval lengths).

    Args:
        weights, t: ``[m]`` packed samples (``t`` in the units of ``depth`` and ``std``).
        ray_ids: ``[m]`` int64 the ray of each sample, in ``[0, n)``.
        depth, std: ``[n]`` each ray's depth and its uncertainty (> 0).
    Example:
        >>> # 0.8 of the weight at the depth, 0.2 far in front of it: -log(0.01 + 0.8)
        >>> w, t, ids = torch.tensor([0.2, 0.8]), torch.tensor([0.5, 1.0]), torch.tensor([0, 0])
        >>> loss = sparse_depth_loss_packed(w, t, ids, torch.ones(1), torch.full((1,), 0.01))
        >>> round(float(loss[0]), 4)
        0.2107
    """
    g = torch.exp(-0.5 * ((t - depth[ray_ids]) / std[ray_ids]).square())  # [m]
    mass = torch.zeros(len(depth), dtype=weights.dtype, device=weights.device)
    mass = mass.index_add(0, ray_ids, weights * g.to(weights.dtype))
    return -torch.log(eps + mass)


def trunc_exp(x: Tensor) -> Tensor:
    """``exp`` with the argument clamped to 15 (Instant NGP's density activation, overflow-safe)."""
    return torch.exp(x.clamp(max=15.0))
