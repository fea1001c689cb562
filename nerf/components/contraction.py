"""Scene contraction of unbounded space into a bounded shell, and the ray spacing that goes with it.

Notation: ``x`` a point in the *normalised scene box* frame (:mod:`nerf.models.vanilla`: the box
centre at the origin, divided by the box's half-size, so the box lies in ``[-1, 1]^3``);
``r = ||x||_inf`` its inf-norm, so the region left as it is (``r <= 1``) is exactly the cube that
holds the box. The contraction (mip-NeRF 360, Barron et al. 2022, Eq. 10, with the inf-norm as
nerfacto's ``order=inf``)::

    contract(x) = x                          for r <= 1
                  (2 - 1 / r) x / r          for r > 1

maps all of space into ``[-2, 2]^3``: continuous at ``r = 1``, the contracted norm ``2 - 1/r``
increasing in ``r`` towards 2. The fields and the occupancy grid of a contracted model live in
*grid coordinates* ``g = contract(x) / 2`` in ``[-1, 1]^3`` (:func:`grid_coords`): the box holds
the central half of each axis.

Ray spacing (:class:`Spacing`, :func:`ray_spacing`): a ray ``o + t d`` (unit ``d``, ``t`` a
normalised distance, ``ray_t``) is sampled at uniform steps of a stepping coordinate ``u(t)`` that
is linear inside the cube and uniform in disparity outside it; with ``q = n_out * step`` a ray takes
at most ``n_out`` steps from the cube to infinity (and as many from a camera outside to the cube).
Rays end at :data:`FAR`. Densities of a contracted model are per unit of ``u``, not of ``t``: a
sample's optical depth is ``sigma * du`` (``du = dt`` inside the cube;
docs/decisions.md#nerf-contraction). Depths stay expected ``t``. Guards: :func:`safe_inv` and the
clamps of :meth:`Spacing.t_of`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from nerf.components.samplers import ray_aabb

FAR = 1e10  # rays of a contracted model end here (normalised units): effectively infinity
MIN_DEN = 1e-12  # denominators of the spacing's closed forms are kept above this (see safe_inv)


def safe_inv(x: Tensor, eps: float = MIN_DEN) -> Tensor:
    """``1 / max(x, eps)``: finite for every ``x >= 0`` (value and gradient)."""
    return 1.0 / x.clamp_min(eps)


def inf_norm(x: Tensor) -> Tensor:
    """``[..., 3] -> [...]`` the largest absolute coordinate."""
    return x.abs().amax(-1)


def contract(x: Tensor) -> Tensor:
    """``[..., 3] -> [..., 3]`` in ``[-2, 2]^3`` (module docstring): ``x`` inside the cube, else
    ``(2 - 1/r) x / r`` with ``r = ||x||_inf``. Finite for every finite ``x`` (and for ``|x|`` up to
    float max: ``x / r`` is computed before the scale).

    >>> contract(torch.tensor([[0.5, 0.0, 0.0], [4.0, 2.0, 0.0]]))
    tensor([[0.5000, 0.0000, 0.0000],
            [1.7500, 0.8750, 0.0000]])
    """
    r = inf_norm(x)[..., None]
    outside = r > 1.0
    safe_r = torch.where(outside, r, torch.ones_like(r))
    return torch.where(outside, (2.0 - 1.0 / safe_r) * (x / safe_r), x)


def grid_coords(x: Tensor) -> Tensor:
    """``[..., 3]`` normalised points -> grid coordinates ``contract(x) / 2``.

    The coordinates the fields and the occupancy grid of a contracted model take.
    """
    return 0.5 * contract(x)


def grid_scale(x: Tensor) -> Tensor:
    """``[...]`` the isotropic local scale of :func:`grid_coords` at normalised points ``x``
    ``[..., 3]``: how much a small footprint around ``x`` shrinks in grid coordinates (``1/2``
    inside the cube; outside, with ``r = ||x||_inf``, the geometric mean of the radial ``1 / r^2``
    and the two tangential ``(2 - 1/r) / r`` stretches, halved).

    >>> grid_scale(torch.tensor([[0.5, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    tensor([0.5000, 0.1705])
    """
    r = torch.clamp(inf_norm(x), min=1.0)
    return 0.5 * ((1.0 / r**2) * ((2.0 - 1.0 / r) / r) ** 2) ** (1.0 / 3.0)


class Spacing(NamedTuple):
    """Per-ray stepping coordinate ``u(t)`` (module docstring); every field is ``[n, 1]``.

    Each ray has a *pivot* ``[p0, p1]``: its segment inside the cube (``r_p = 1``), or, for a ray
    that misses the cube, the point where it passes closest to the box centre (``p0 = p1``, ``r_p``
    the inf-norm there, > 1). With ``L = p1 - p0``::

        u(t) = -q (1/r_p - 1/(r_p + p0 - t))       t < p0          (disparity towards the cube)
               t - p0                              p0 <= t <= p1   (inside: linear)
               L + q (1/r_p - 1/(r_p + t - p1))    t > p1          (beyond: uniform in 1/distance)

    ``u`` is continuous and increasing, ``du/dt = q/(r_p + |t - p|)^2`` outside (``q`` times the
    contraction's radial derivative ``1/r^2`` along a ray that leaves the box), 1 inside; from the
    cube out to ``t -> inf`` it covers less than ``q / r_p``, so however far a ray goes the far
    scene costs a bounded number of samples. Every closed form divides by ``1/r_p +- (u - ...)``,
    which the range of ``u`` keeps positive.
    """

    p0: Tensor  # pivot start (cube entry, or the closest approach for a ray that misses the cube)
    p1: Tensor  # pivot end (cube exit; p0 for a miss)
    r: Tensor  # inf-norm at the pivot: 1 for rays that cross the cube, more for those that miss it
    q: Tensor  # the outside's scale in u (module docstring)
    t_lo: Tensor  # where the ray starts (its near)
    t_hi: Tensor  # where it ends (FAR)
    u_lo: Tensor  # u(t_lo)
    u_hi: Tensor  # u(t_hi)

    def select(self, idx: Tensor) -> Spacing:
        """The rays ``idx`` of this spacing."""
        return Spacing(*(f[idx] for f in self))

    def t_of(self, u: Tensor) -> Tensor:
        """``t(u)``, the inverse of ``u(t)``, clamped to ``[t_lo, t_hi]``: ``[n, K] -> [n, K]``."""
        inv_r = 1.0 / self.r
        length = self.p1 - self.p0
        front = self.p0 - (safe_inv(inv_r + u / self.q) - self.r)
        beyond = self.p1 + (safe_inv(inv_r - (u - length) / self.q) - self.r)
        t = torch.where(u < 0, front, torch.where(u > length, beyond, self.p0 + u))
        return torch.minimum(torch.maximum(t, self.t_lo), self.t_hi)


def u_of(sp: Spacing, t: Tensor) -> Tensor:
    """``u(t)`` of the module docstring (the forward map, for tests and the range): ``[n, K]``."""
    inv_r = 1.0 / sp.r
    length = sp.p1 - sp.p0
    front = -sp.q * (inv_r - safe_inv(sp.r + (sp.p0 - t)))
    beyond = length + sp.q * (inv_r - safe_inv(sp.r + (t - sp.p1)))
    return torch.where(t < sp.p0, front, torch.where(t > sp.p1, beyond, t - sp.p0))


def ray_spacing(
    o: Tensor, d: Tensor, near: float = 0.0, far: float = FAR, q: float = 1.0
) -> Spacing:
    """The :class:`Spacing` of normalised rays ``o + t d`` (``[n, 3]`` each, unit ``d``) over
    ``[near, far]``, with the outside scaled by ``q`` (module docstring)."""
    one = torch.ones(3, device=o.device, dtype=o.dtype)
    b = ray_aabb(o, d, -one, one, min_near=near)
    # closest approach to the box centre (for rays that miss the cube), not before the ray's start
    tc = (-(o * d).sum(-1, keepdim=True)).clamp_min(near)
    rc = inf_norm(o + tc * d)[:, None].clamp_min(1.0)
    hit = b.hit[:, None]
    p0 = torch.where(hit, b.near, tc)
    p1 = torch.where(hit, b.far, tc)
    r = torch.where(hit, torch.ones_like(rc), rc)
    t_lo = torch.full_like(p0, near)
    t_hi = torch.full_like(p0, far)
    sp = Spacing(p0, p1, r, torch.full_like(p0, q), t_lo, t_hi, t_lo, t_lo)
    return sp._replace(u_lo=u_of(sp, t_lo), u_hi=u_of(sp, t_hi))
