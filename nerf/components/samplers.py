"""Where to put samples along rays: ray-box bounds, stratified sampling, inverse-CDF resampling.

Rays are ``o + t d`` with unit ``d``; ``t`` is a distance (``ray_t``). Randomness comes only from an
explicit ``torch.Generator`` so that training can be resumed bit for bit.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class Bounds(NamedTuple):
    near: Tensor  # [n, 1]
    far: Tensor  # [n, 1], >= near; near == far for rays that miss the box
    hit: Tensor  # [n] bool


def ray_aabb(
    origins: Tensor, dirs: Tensor, lo: Tensor, hi: Tensor, min_near: float = 0.0
) -> Bounds:
    """Slab intersection of rays with the box ``[lo, hi]``.

    Args:
        origins, dirs: ``[n, 3]``; lo, hi: ``[3]``.
        min_near: rays start no closer than this (a camera inside the box starts at its centre).
    Returns:
        Bounds with ``near = far`` (= ``min_near``) for rays that miss the box, so they carry no
        samples' worth of length and render as pure background.
    """
    with torch.no_grad():
        safe_d = torch.where(
            dirs.abs() < 1e-12,
            torch.full_like(dirs, 1e-12) * torch.where(dirs < 0, -1.0, 1.0),
            dirs,
        )
        inv = 1.0 / safe_d
        t0 = (lo - origins) * inv
        t1 = (hi - origins) * inv
        t_min = torch.minimum(t0, t1).amax(-1, keepdim=True).clamp_min(min_near)
        t_max = torch.maximum(t0, t1).amin(-1, keepdim=True)
        hit = (t_max > t_min).squeeze(-1)
        near = torch.where(hit[:, None], t_min, torch.full_like(t_min, min_near))
        far = torch.where(hit[:, None], t_max, near)
    return Bounds(near, far, hit)


def stratified_samples(
    near: Tensor, far: Tensor, n: int, generator: torch.Generator | None, perturb: bool = True
) -> Tensor:
    """``t_i ~ U[t_n + (i-1)/N (t_f - t_n), t_n + i/N (t_f - t_n)]`` (NeRF Eq. 2).

    Args:
        near, far: ``[n_rays, 1]``.
    Returns:
        ``[n_rays, n]`` sorted samples in ``[near, far]``; bin centres when ``perturb`` is False.
    """
    i = torch.arange(n, device=near.device, dtype=near.dtype)
    if perturb:
        u = torch.rand(
            (near.shape[0], n), generator=generator, device=near.device, dtype=near.dtype
        )
    else:
        u = torch.full((near.shape[0], n), 0.5, device=near.device, dtype=near.dtype)
    frac = (i + u) / n
    return near + (far - near) * frac


def sample_pdf(
    edges: Tensor,
    weights: Tensor,
    n: int,
    generator: torch.Generator | None,
    perturb: bool = True,
    padding: float = 1e-5,
) -> Tensor:
    """Inverse-CDF sampling of the piecewise-constant PDF given by ``weights`` on bins ``edges``.

    Args:
        edges: ``[n_rays, B + 1]`` sorted bin boundaries.
        weights: ``[n_rays, B]`` non-negative (need not sum to 1; all zeros gives a uniform PDF).
        n: samples per ray.
        perturb: random ``u`` (training) or evenly spaced ``u`` (deterministic rendering).
        padding: added to every weight so no bin has zero probability.
    Returns:
        ``[n_rays, n]`` sorted samples inside ``[edges[:, 0], edges[:, -1]]``.
    """
    weights = torch.nan_to_num(weights.detach(), nan=0.0, posinf=0.0).clamp_min(0.0) + padding
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cumsum(pdf, -1).clamp(max=1.0)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)  # [n_rays, B + 1]
    cdf[:, -1] = 1.0
    if perturb:
        u = torch.rand(
            (edges.shape[0], n), generator=generator, device=edges.device, dtype=edges.dtype
        )
        u, _ = torch.sort(u, -1)
    else:
        u = (torch.arange(n, device=edges.device, dtype=edges.dtype) + 0.5) / n
        u = u.expand(edges.shape[0], n).contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = torch.gather(cdf, -1, idx - 1), torch.gather(cdf, -1, idx)
    e0, e1 = torch.gather(edges, -1, idx - 1), torch.gather(edges, -1, idx)
    span = c1 - c0
    frac = torch.where(
        span > 0, (u - c0) / torch.where(span > 0, span, torch.ones_like(span)), torch.zeros_like(u)
    )
    t = e0 + frac.clamp(0.0, 1.0) * (e1 - e0)
    t = torch.minimum(torch.maximum(t, edges[:, :1]), edges[:, -1:])
    return torch.sort(t, -1).values
