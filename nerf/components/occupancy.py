"""The occupancy grid and the ray marcher: empty space skipped, samples packed per ray.

The grid holds, per cell of the normalised cube, whether the density there exceeds the
threshold that makes a step opaque enough to matter; :func:`march` turns rays into packed
samples (``ray_ids``, ``t``) inside occupied cells, :func:`render_terminated` renders without
gradients and stops each ray once it is opaque. ``t`` is ``ray_t`` in normalised units.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nerf.components.contraction import Spacing, grid_coords
from nerf.components.volume import (
    SIGMA_MAX,
    accumulate_along_rays,
    trunc_exp,
    weights_from_density_packed,
)
from nerf.kernels import extensions as kernels


class OccupancyGrid(nn.Module):
    """Which cells of the normalised box may hold density (``res^3`` cells over ``[-1, 1]^3``).

    ``density`` is a running max with decay: at each update
    ``density = max(decay * density, sigma)`` with ``sigma`` the field's density at a random point
    of each cell; a cell is occupied when its value exceeds ``min(mean, threshold)``, where
    ``threshold`` is the density that gives opacity ``alpha_threshold`` over one marching step.
    Before the first update every cell is occupied.
    """

    def __init__(self, res: int, step: float, alpha_threshold: float = 0.01, decay: float = 0.95):
        super().__init__()
        self.res = res
        self.decay = decay
        self.threshold = -math.log(1.0 - alpha_threshold) / step
        self.register_buffer("density", torch.zeros(res**3))
        self.register_buffer("occupied", torch.ones(res**3, dtype=torch.bool))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    def cell_index(self, x: Tensor) -> Tensor:
        i = ((x + 1.0) * 0.5 * self.res).long().clamp(0, self.res - 1)
        return i[..., 0] + self.res * (i[..., 1] + self.res * i[..., 2])

    def query(self, x: Tensor) -> Tensor:
        return self.occupied[self.cell_index(x)]

    def cell_centres(self) -> Tensor:
        r = self.res
        idx = torch.arange(r**3, device=self.density.device)
        ijk = torch.stack([idx % r, (idx // r) % r, idx // (r * r)], -1).float()
        return (ijk + 0.5) / r * 2.0 - 1.0

    @torch.no_grad()
    def update(self, density_fn, generator: torch.Generator | None, chunk: int = 1 << 18) -> None:
        """Refresh from the field: density at each cell's centre and at a random point in it (max),
        then the occupied set is dilated by one cell so that a cell whose dense part both probes
        missed is still kept when a neighbour saw density (conservative: never culls geometry
        adjacent to detected density)."""
        centres = self.cell_centres()
        jitter = (torch.rand(centres.shape, generator=generator, device=centres.device) - 0.5) * (
            2.0 / self.res
        )
        sig = torch.zeros(len(centres), device=centres.device)
        for pts in (centres, centres + jitter):
            s = torch.cat([density_fn(pts[i : i + chunk]) for i in range(0, len(pts), chunk)])
            sig = torch.maximum(sig, torch.nan_to_num(s, nan=0.0, posinf=SIGMA_MAX))
        first = int(self.updates) == 0
        self.density.copy_(sig if first else torch.maximum(self.density * self.decay, sig))
        thr = min(float(self.density.mean()), self.threshold)
        occ = (self.density > thr).float().reshape(1, 1, self.res, self.res, self.res)
        occ = torch.nn.functional.max_pool3d(occ, 3, stride=1, padding=1)
        self.occupied.copy_(occ.reshape(-1) > 0)
        self.updates += 1

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())

    # nerfacc's estimator interface: the model asks the grid for samples and for its upkeep

    def update_every_n_steps(
        self, step: int, density_fn, generator: torch.Generator | None, n: int, warmup: int = 0
    ) -> bool:
        """:meth:`update` from ``density_fn`` on every ``n``-th step from ``warmup`` on (``n`` 0:
        never); True when it updated."""
        if not n or step < warmup or step % n:
            return False
        self.update(density_fn, generator)
        return True

    def sampling(
        self,
        o: Tensor,
        d: Tensor,
        near: Tensor,
        far: Tensor,
        step: float,
        generator: torch.Generator | None,
        jitter: bool,
        spacing: Spacing | None = None,
    ) -> Packed:
        """The packed samples of the rays ``o + t d`` in occupied cells (:func:`march`)."""
        return march(o, d, near, far, self, step, generator, jitter, spacing)


class Packed(NamedTuple):
    ray_ids: Tensor  # [m] long, non-decreasing
    t: Tensor  # [m] sample positions (normalised units)
    # [m] interval lengths (normalised units; a contracted model's: of its stepping coordinate u)
    dt: Tensor
    # [m] positions in the stepping coordinate (t, or a contracted model's u): the coordinate the
    # intervals dt are measured in (the distortion loss's,
    # nerf.components.volume.distortion_loss_packed)
    s: Tensor | None = None


def _march_range(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    u: Tensor,
    k0: int,
    k1: int,
    spacing: Spacing | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Candidate steps ``k0 <= k < k1`` of every ray: ``(ray index, k, t, u)`` of those in occupied
    cells.

    Without ``spacing``, uniform steps in ``t`` from ``near`` (``u`` is then ``None``); with it,
    uniform steps in the spacing's stepping coordinate (:mod:`nerf.components.contraction`), the
    grid queried in contracted space. Both run the fused marcher
    (:func:`nerf.kernels.extensions.march_range`,
    :func:`~nerf.kernels.extensions.march_range_contracted`, equal bit for bit) where it is built
    and no gradient is asked of ``t`` or ``u``; otherwise :func:`_march_range_reference`."""
    if spacing is None:
        if _fused_marcher_applies((o, d, near, far, u), (near, u), grid.res, k0, k1):
            ray, k, t = kernels.march_range(
                o, d, near, far, u, grid.occupied, grid.res, step, k0, k1
            )
            return ray, k, t, None
    elif _fused_marcher_applies((o, d, u, *spacing), (u, *spacing), grid.res, k0, k1):
        return kernels.march_range_contracted(
            o, d, u, spacing, grid.occupied, grid.res, step, k0, k1
        )
    return _march_range_reference(o, d, near, far, grid, step, u, k0, k1, spacing)


def _fused_marcher_applies(
    inputs: tuple[Tensor, ...], differentiable: tuple[Tensor, ...], res: int, k0: int, k1: int
) -> bool:
    """float32 CPU ``inputs`` within the kernel's index range, the kernel built, and no autograd
    graph wanted through the returned ``t`` (and ``u``), which are differentiable in
    ``differentiable`` (the uncontracted ``t = near + (k + u) step`` in ``near`` and the jitter
    ``u``; a contracted ray's in ``u`` and its spacing)."""
    if any(a.dtype != torch.float32 for a in inputs):
        return False
    if res > kernels.MARCH_MAX_RES or (
        k0 < k1 and (k0 < -kernels.MARCH_MAX_STEPS or k1 > kernels.MARCH_MAX_STEPS)
    ):
        return False
    if torch.is_grad_enabled() and any(a.requires_grad for a in differentiable):
        return False
    return kernels.march_available(inputs[0].device)


def _march_range_reference(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    u: Tensor,
    k0: int,
    k1: int,
    spacing: Spacing | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Plain-PyTorch :func:`_march_range` over ``[n, K]`` candidate tensors (the fused marcher's
    oracle)."""
    k = torch.arange(k0, k1, device=o.device, dtype=o.dtype)
    if spacing is None:
        t = near + (k[None] + u) * step  # [n, K]
        valid = t < far
        x = o[:, None, :] + t[..., None] * d[:, None, :]
        valid &= grid.query(x)
        ray, kk = valid.nonzero(as_tuple=True)
        return ray, kk + k0, t[ray, kk], None
    uu = spacing.u_lo + (k[None] + u) * step  # [n, K]
    valid = uu < spacing.u_hi
    t = spacing.t_of(uu)
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    valid &= grid.query(grid_coords(x))
    ray, kk = valid.nonzero(as_tuple=True)
    return ray, kk + k0, t[ray, kk], uu[ray, kk]


def _packed(
    ray_ids: Tensor,
    t: Tensor,
    near: Tensor,
    far: Tensor,
    step: float,
    uu: Tensor | None = None,
    spacing: Spacing | None = None,
) -> Packed:
    if spacing is None:
        # Interval of each sample: [t - step/2, t + step/2] clipped to [near, far].
        lo = torch.maximum(t - 0.5 * step, near[ray_ids, 0])
        hi = torch.minimum(t + 0.5 * step, far[ray_ids, 0])
        return Packed(ray_ids, t, (hi - lo).clamp_min(0.0), t)
    # Interval of each sample in the stepping coordinate: [u - step/2, u + step/2] clipped to the
    # ray's range (a contracted model's densities are per unit of u: nerf.components.contraction).
    lo = torch.maximum(uu - 0.5 * step, spacing.u_lo[ray_ids, 0])
    hi = torch.minimum(uu + 0.5 * step, spacing.u_hi[ray_ids, 0])
    return Packed(ray_ids, t, (hi - lo).clamp_min(0.0), uu)


def _n_steps(near: Tensor, far: Tensor, step: float, spacing: Spacing | None) -> int:
    """Steps of the longest ray (in ``t`` without ``spacing``, in its stepping coordinate with
    it)."""
    if not len(near):
        return 0
    span = (far - near) if spacing is None else (spacing.u_hi - spacing.u_lo)
    return math.ceil(float(span.max()) / step)


def _jitter(n: int, device, generator, jitter: bool) -> Tensor:
    if jitter:
        return torch.rand((n, 1), generator=generator, device=device)
    return torch.full((n, 1), 0.5, device=device)


def march(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    generator: torch.Generator | None,
    jitter: bool,
    spacing: Spacing | None = None,
) -> Packed:
    """Uniform samples in occupied cells (see module docstring). ``near, far``: ``[n, 1]``;
    ``spacing``: a contracted model's (:mod:`nerf.components.contraction`, which then replaces
    ``near, far``)."""
    n = o.shape[0]
    k_max = _n_steps(near, far, step, spacing)
    if k_max == 0:
        e = torch.zeros(0, device=o.device)
        return Packed(e.long(), e, e)
    ray, _, t, uu = _march_range(
        o, d, near, far, grid, step, _jitter(n, o.device, generator, jitter), 0, k_max, spacing
    )
    return _packed(ray, t, near, far, step, uu, spacing)


def _segments(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    u: Tensor,
    tau_sum: Tensor,
    eps: float,
    segment: int,
    spacing: Spacing | None = None,
):
    """Yield ``(active rays, ray, k, t, u, packed)`` per segment of ``segment`` steps. The caller
    adds each segment's optical depth into ``tau_sum``; rays whose transmittance fell below ``eps``
    (or that left the box) are dropped before the next segment."""
    k_max = _n_steps(near, far, step, spacing)
    active = torch.arange(len(o), device=o.device)
    for k0 in range(0, k_max, segment):
        if len(active) == 0:
            return
        sp = spacing.select(active) if spacing is not None else None
        ray, k, t, uu = _march_range(
            o[active],
            d[active],
            near[active],
            far[active],
            grid,
            step,
            u[active],
            k0,
            k0 + segment,
            sp,
        )
        if len(t):
            yield active, ray, k, t, uu, _packed(ray, t, near[active], far[active], step, uu, sp)
        if spacing is None:
            left = near[active, 0] + (k0 + segment) * step < far[active, 0]
        else:
            left = sp.u_lo[:, 0] + (k0 + segment) * step < sp.u_hi[:, 0]
        still = (torch.exp(-tau_sum[active]) > eps) & left
        active = active[still]


def footprint_std(t: Tensor, radii: Tensor) -> Tensor:
    """``[m]`` per-axis standard deviation of the footprint of samples at ``t`` ``[m]`` on rays of
    cone radius ``radii`` ``[m]`` per unit ``t``: a disc of radius ``r`` has per-axis variance
    ``r^2 / 4`` (:mod:`nerf.components.rays`)."""
    return 0.5 * t * radii


@torch.no_grad()
def march_terminated(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    generator: torch.Generator | None,
    jitter: bool,
    density_fn,
    eps: float,
    segment: int = 32,
    spacing: Spacing | None = None,
    radii: Tensor | None = None,
) -> Packed:
    """Like :func:`march`, with early ray termination: rays advance ``segment`` steps at a time; a
    density-only pass per segment carries each ray's optical depth forward, samples behind
    transmittance ``eps`` are dropped and finished rays stop marching. ``density_fn`` takes
    normalised points (a contracted model's contracts them itself), and with ``radii`` ``[n]``
    (cone radius per unit ``t``) each sample's footprint std ``t * radii / 2`` as well."""
    n = o.shape[0]
    u = _jitter(n, o.device, generator, jitter)
    tau_sum = torch.zeros(n, dtype=torch.float64, device=o.device)
    keep_ray, keep_k, keep_t, keep_u = [], [], [], []
    for active, ray, k, t, uu, p in _segments(
        o, d, near, far, grid, step, u, tau_sum, eps, segment, spacing
    ):
        gid = active[ray]
        x = o[gid] + t[:, None] * d[gid]
        sigma = density_fn(x) if radii is None else density_fn(x, footprint_std(t, radii[gid]))
        w = weights_from_density_packed(
            sigma.double(), p.dt.double(), ray, tau_before=tau_sum[active]
        )
        ok = w.transmittance > eps
        keep_ray.append(gid[ok])
        keep_k.append(k[ok])
        keep_t.append(t[ok])
        if uu is not None:
            keep_u.append(uu[ok])
        tau_sum.index_add_(0, gid, w.optical_depth)
    if not keep_t:
        e = torch.zeros(0, device=o.device)
        return Packed(e.long(), e, e)
    ray_ids, ks, ts = torch.cat(keep_ray), torch.cat(keep_k), torch.cat(keep_t)
    order = torch.argsort(ray_ids * (int(ks.max()) + 1) + ks)
    us = torch.cat(keep_u)[order] if keep_u else None
    return _packed(ray_ids[order], ts[order], near, far, step, us, spacing)


# Samples per round of the gradient-free renderer: each ray's occupied samples are evaluated this
# many at a time, so the samples of its last round behind the surface are evaluated for nothing;
# fewer per round waste fewer of them and cost more passes
# (docs/results/benchmarks.md#rendering-without-gradients).
RENDER_SEGMENT = 8


class SplitField(NamedTuple):
    """A field in two parts, so rendering can skip the colour of samples that cannot be seen:
    ``trunk(x [m, 3]) -> h [m, 1 + F]`` (density logit first) and
    ``colour(h [k, 1 + F], d [k, 3]) -> [k, 3]``."""

    trunk: Callable[[Tensor], Tensor]
    colour: Callable[[Tensor, Tensor], Tensor]


@torch.no_grad()
def render_terminated(
    o: Tensor,
    d: Tensor,
    near: Tensor,
    far: Tensor,
    grid: OccupancyGrid,
    step: float,
    field,
    eps: float,
    segment: int = RENDER_SEGMENT,
    spacing: Spacing | None = None,
    radii: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Gradient-free rendering with early termination: every ray's occupied samples are marched once
    (:func:`march`, unjittered), then evaluated ``segment`` samples of each ray at a time; colour,
    opacity and depth accumulate per ray, and a ray stops when its transmittance falls below ``eps``
    (or its samples run out). Returns the per-ray sums
    ``(rgb [n, 3], opacity [n, 1], depth_unnormalised [n, 1])`` (finish them with
    :func:`nerf.components.volume.composite_from_sums`) and the number of samples evaluated; they
    equal :func:`nerf.components.volume.composite_packed` of the same samples.

    ``field``: ``(x, d) -> FieldOutput``, or a :class:`SplitField`, whose colour is then evaluated
    only for samples in front of transmittance ``eps`` with a non-zero weight (the samples of a
    round behind a ray's surface add at most ``eps`` of its colour; opacity and depth still count
    them). With ``radii`` ``[n]`` the field (or trunk) also gets each sample's footprint std
    (:func:`footprint_std`)."""
    n = o.shape[0]
    rgb = torch.zeros(n, 3, device=o.device)
    acc = torch.zeros(n, 1, device=o.device)
    dep = torch.zeros(n, 1, device=o.device)
    p = march(o, d, near, far, grid, step, None, False, spacing)  # ray-major, then along each ray
    counts = torch.bincount(p.ray_ids, minlength=n)  # [n] occupied samples of each ray
    starts = torch.cumsum(counts, 0) - counts  # [n] each ray's first sample in p
    tau_sum = torch.zeros(n, dtype=torch.float64, device=o.device)
    lane = torch.arange(segment, device=o.device)
    active = torch.nonzero(counts > 0).squeeze(1)
    split = isinstance(field, SplitField)
    count, first = 0, 0
    while len(active):
        rank = first + lane  # [S] the round's sample ranks along a ray
        take = rank[None, :] < counts[active, None]  # [a, S]
        idx = (starts[active, None] + rank[None, :])[take]  # [m] ray-major
        # [m] into active
        ray = torch.repeat_interleave(torch.arange(len(active), device=o.device), take.sum(1))
        gid = active[ray]
        t = p.t[idx]
        x = o[gid] + t[:, None] * d[gid]
        extra = () if radii is None else (footprint_std(t, radii[gid]),)
        if split:
            h = field.trunk(x, *extra)
            sigma = trunc_exp(h[:, 0].float())
        else:
            out = field(x, d[gid], *extra)
            sigma = out.sigma[:, 0]
        pw = weights_from_density_packed(
            sigma.double(), p.dt[idx].double(), ray, tau_before=tau_sum[active]
        )
        w = pw.weights.float()
        acc[active] += accumulate_along_rays(w, ray, len(active))
        dep[active] += accumulate_along_rays(w, ray, len(active), t[:, None])
        if split:
            seen = torch.nonzero((pw.transmittance > eps) & (w > 0)).squeeze(1)
            colour = field.colour(h[seen], d[gid[seen]]).float()
            rgb[active] += accumulate_along_rays(w[seen], ray[seen], len(active), colour)
        else:
            rgb[active] += accumulate_along_rays(w, ray, len(active), out.rgb.float())
        tau_sum.index_add_(0, gid, pw.optical_depth)
        count += len(idx)
        first += segment
        active = active[(torch.exp(-tau_sum[active]) > eps) & (counts[active] > first)]
    return rgb, acc, dep, count
