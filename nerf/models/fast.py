"""Fast radiance fields: a hash-grid field, an occupancy grid, packed ray marching.

Same seams as the paper model: the field is a callable ``(x, d) -> FieldOutput`` (plus a cheaper
``density(x)``), the sampler (:class:`OccupancyGrid` + :func:`march`) is separate from the
quadrature, and :class:`FastModel` returns the same :class:`~nerf.models.vanilla.RenderResult`.

Packed samples: the samples of a batch are one flat list sorted by ray, then by ``t``; ``ray_ids``
``[m]`` says which ray each belongs to. This module only marches; the quadrature of packed samples
(weights, per-ray accumulation, compositing) is :mod:`nerf.components.volume`'s.

Marching (in the normalised box, units of ``[-1, 1]^3``): uniform steps of ``dt`` between the
ray's box entry and exit, jittered by one random offset per ray during training; samples in
cells the occupancy grid marks empty are skipped. Early ray termination (:func:`march_terminated`):
rays advance a segment of steps at a time with a density-only pass without gradients; samples
behind transmittance ``early_stop_eps`` are dropped and finished rays stop, before the full pass.

Contracted models (``SamplingConfig.contraction``, for captures whose background is real): the field
and the occupancy grid live in the grid coordinates ``contract(x) / 2`` of
:mod:`nerf.components.contraction`, every ray is marched from its origin to effectively infinity, at
uniform steps of ``dt`` inside the box and uniform in disparity outside it
(:class:`~nerf.components.contraction.Spacing`); the box is then not a bound, only where space stops
being linear.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nerf.components.background import EnvironmentTexture
from nerf.components.colour import OPPONENT
from nerf.components.contraction import Spacing, grid_coords, ray_spacing
from nerf.components.encodings import HashGrid, sh_band_window, sh_encode
from nerf.components.tinymlp import mlp
from nerf.components.volume import (
    SIGMA_MAX,
    Composite,
    accumulate_along_rays,
    composite_from_sums,
    composite_packed,
    distortion_loss_packed,
    weights_from_density_packed,
)
from nerf.config import HashGridFieldConfig, SamplingConfig
from nerf.fields.mlp import FieldOutput
from nerf.kernels import extensions as kernels
from nerf.models.base import RadianceModel, TrainingCallback
from nerf.models.vanilla import (
    RenderResult,
    composite_to_world,
    fixed_background,
    normalise_rays,
    register_background,
)
from nerf.types import RayBatch, SceneBox


def trunc_exp(x: Tensor) -> Tensor:
    """``exp`` with the argument clamped to 15 (Instant NGP's density activation, overflow-safe)."""
    return torch.exp(x.clamp(max=15.0))


class FastField(nn.Module):
    """Hash grid -> tiny density MLP (+ geometry features) -> colour MLP with SH directions."""

    def __init__(self, cfg: HashGridFieldConfig, use_kernel: bool = True):
        super().__init__()
        self.cfg = cfg
        # positional_encoding = False (the ablation's "no encoding"): raw coordinates into the MLP.
        self.grid = (
            HashGrid(
                cfg.levels,
                cfg.features_per_level,
                cfg.log2_table_size,
                cfg.base_resolution,
                cfg.finest_resolution,
                use_kernel=use_kernel,
            )
            if cfg.positional_encoding
            else None
        )
        h = cfg.hidden_width
        self.geo_dim = 15
        n_in = self.grid.n_out if self.grid is not None else 3
        self.density_net = nn.Sequential(
            nn.Linear(n_in, h), nn.ReLU(), nn.Linear(h, 1 + self.geo_dim)
        )
        residual = cfg.view_dependence and cfg.color_model == "residual"
        d_in = self.geo_dim + (cfg.sh_degree**2 if cfg.view_dependence and not residual else 0)
        self.color_net = nn.Sequential(
            nn.Linear(d_in, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 3)
        )
        self.residual_net = None
        if residual:  # [features, SH(d)] -> a correction of the colour logits, zero at the start
            self.residual_net = nn.Sequential(
                nn.Linear(self.geo_dim + cfg.sh_degree**2, h), nn.ReLU(), nn.Linear(h, 3)
            )
            nn.init.zeros_(self.residual_net[-1].weight)
            nn.init.zeros_(self.residual_net[-1].bias)

        # opponent: the last layer has one row per opponent channel
        # (nerf.components.colour.OPPONENT), rotated to RGB logits, so Adam scales the chroma rows'
        # updates by their own gradients' statistics instead of the luminance residual that
        # dominates each RGB row
        if cfg.color_basis == "opponent":
            self.register_buffer("opponent_to_rgb", torch.tensor(OPPONENT), persistent=False)
        else:
            self.opponent_to_rgb = None

        # the SH bands' weights, saved with the weights (rendering uses the last)
        if cfg.dir_warmup_steps > 0:
            self.register_buffer("sh_window", sh_band_window(cfg.sh_degree, 0.0))
        else:
            self.sh_window = None

    def set_warmup_step(self, step: int) -> None:
        """Fade the direction's SH bands in (``HashGridFieldConfig.dir_warmup_steps``)."""
        if self.sh_window is not None:
            self.sh_window.copy_(
                sh_band_window(self.cfg.sh_degree, step / self.cfg.dir_warmup_steps)
            )

    def _sh(self, d: Tensor, dtype: torch.dtype) -> Tensor:
        sh = sh_encode(d, self.cfg.sh_degree)
        if self.sh_window is not None:
            sh = sh * self.sh_window
        return sh.to(dtype)

    def _trunk(self, x: Tensor) -> Tensor:
        return mlp(self.density_net, self.grid(x) if self.grid is not None else x)

    def density(self, x: Tensor) -> Tensor:
        """``[n, 3] -> [n]`` density (per normalised unit length)."""
        return trunc_exp(self._trunk(x)[:, 0].float())

    def trunk(self, x: Tensor) -> Tensor:
        """``[n, 3] -> [n, 1 + geo_dim]``: the density logit and the geometry features (see
        :meth:`colour`)."""
        return self._trunk(x)

    def forward(self, x: Tensor, d: Tensor) -> FieldOutput:
        h = self._trunk(x)
        return FieldOutput(self.colour(h, d), trunc_exp(h[:, :1].float()))

    def colour(self, h: Tensor, d: Tensor) -> Tensor:
        """``[n, 3]`` colour in [0, 1] from :meth:`trunk`'s ``h [n, 1 + geo_dim]`` and directions
        ``d [n, 3]``."""
        geo = h[:, 1:]
        if self.residual_net is not None:
            logits = mlp(self.color_net, geo) + mlp(
                self.residual_net, torch.cat([geo, self._sh(d, geo.dtype)], -1)
            )
        elif self.cfg.view_dependence:
            logits = mlp(self.color_net, torch.cat([geo, self._sh(d, geo.dtype)], -1))
        else:
            logits = mlp(self.color_net, geo)
        logits = logits.float()
        if self.opponent_to_rgb is not None:
            logits = logits @ self.opponent_to_rgb  # [n, 3] (Y, C1, C2) -> [n, 3] RGB logits
        return torch.sigmoid(logits)


class BackgroundModel(nn.Module):
    """Colour of the environment seen along a direction (for scenes whose background is visible)."""

    def __init__(self, width: int = 32, sh_degree: int = 4):
        super().__init__()
        self.sh_degree = sh_degree
        self.net = nn.Sequential(nn.Linear(sh_degree**2, width), nn.ReLU(), nn.Linear(width, 3))

    def forward(self, d: Tensor) -> Tensor:
        return torch.sigmoid(self.net(sh_encode(d, self.sh_degree)).float())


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
) -> Packed:
    """Like :func:`march`, with early ray termination: rays advance ``segment`` steps at a time; a
    density-only pass per segment carries each ray's optical depth forward, samples behind
    transmittance ``eps`` are dropped and finished rays stop marching. ``density_fn`` takes
    normalised points (a contracted model's contracts them itself)."""
    n = o.shape[0]
    u = _jitter(n, o.device, generator, jitter)
    tau_sum = torch.zeros(n, dtype=torch.float64, device=o.device)
    keep_ray, keep_k, keep_t, keep_u = [], [], [], []
    for active, ray, k, t, uu, p in _segments(
        o, d, near, far, grid, step, u, tau_sum, eps, segment, spacing
    ):
        gid = active[ray]
        sigma = density_fn(o[gid] + t[:, None] * d[gid])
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
    them)."""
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
        if split:
            h = field.trunk(x)
            sigma = trunc_exp(h[:, 0].float())
        else:
            out = field(x, d[gid])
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


class FastModel(RadianceModel):
    """Hash-grid field + occupancy grid + (optional) background model."""

    def __init__(
        self,
        field_cfg: HashGridFieldConfig,
        sampling: SamplingConfig,
        box: SceneBox,
        background: tuple[float, float, float] | None,
        learned_background: bool = False,
        contracted: bool = False,
        background_model: str = "sh",
        background_levels: int = 5,
    ):
        super().__init__()
        self.field = FastField(field_cfg)
        # the field and the grid live in contracted space (nerf.components.contraction)
        self.contracted = contracted
        self.box = box
        self.sampling = sampling
        self.step = 2.0 * math.sqrt(3.0) / sampling.march_steps
        self.grid = OccupancyGrid(
            sampling.occupancy_resolution,
            self.step,
            sampling.alpha_threshold,
            sampling.occupancy_decay,
        )
        register_background(self, background)
        self.bg_model = (
            None
            if not learned_background
            else (
                EnvironmentTexture(background_levels)
                if background_model == "texture"
                else BackgroundModel()
            )
        )
        self.coarse, self.fine = self.field, None  # the trainer's and loaders' view of the fields

    def training_callbacks(self, generator: torch.Generator | None) -> list[TrainingCallback]:
        """Before each step: the direction warm-up and the occupancy-grid update."""
        return [TrainingCallback("before_step", lambda step: self.before_step(step, generator))]

    def occupancy_grid(self) -> OccupancyGrid:
        return self.grid

    def density_fn(self, occupancy: bool = True) -> Callable[[Tensor], Tensor]:
        """The field's density (a contracted model's at the contracted coordinates), times the
        occupancy grid when ``occupancy`` (evaluated only where the renderer would sample)."""

        def density(x: Tensor) -> Tensor:  # [n, 3] normalised -> [n]
            g = grid_coords(x) if self.contracted else x
            if not occupancy:
                return self.field.density(g)
            keep = self.grid.query(g)
            s = torch.zeros(len(g), device=g.device)
            if keep.any():
                s[keep] = self.field.density(g[keep]).float()
            return s

        return density

    def colour_field(self) -> Callable[[Tensor, Tensor], FieldOutput]:
        if self.contracted:
            return lambda x, d: self.field(grid_coords(x), d)
        return self.field

    def before_step(self, step: int, generator: torch.Generator | None) -> None:
        """Occupancy-grid maintenance, called by the trainer before each step."""
        s = self.sampling
        self.field.set_warmup_step(step)
        # hierarchical = False (the ablation's "no proposal sampling"): the grid stays all-occupied.
        if (
            s.hierarchical
            and s.occupancy_update_every
            and step >= s.occupancy_warmup
            and step % s.occupancy_update_every == 0
        ):
            self.grid.update(self.field.density, generator)

    def _contracted_field(self, x: Tensor, d: Tensor) -> FieldOutput:
        return self.field(grid_coords(x), d)

    def _contracted_density(self, x: Tensor) -> Tensor:
        return self.field.density(grid_coords(x))

    def _contracted_trunk(self, x: Tensor) -> Tensor:
        return self.field.trunk(grid_coords(x))

    def forward(
        self, rays: RayBatch, generator: torch.Generator | None = None, train: bool = False
    ) -> RenderResult:
        o, d, near, far = normalise_rays(rays, self.box)
        n = o.shape[0]
        s = self.sampling
        jitter = train and s.perturb
        # contracted: every ray runs from its origin to FAR (nerf.components.contraction), not only
        # through the box
        sp = ray_spacing(o, d, q=self.step * s.contraction_steps) if self.contracted else None
        field = self._contracted_field if self.contracted else self.field
        density = self._contracted_density if self.contracted else self.field.density
        if not train and not torch.is_grad_enabled():
            bg = self.bg_model(d) if self.bg_model is not None else fixed_background(self)
            if isinstance(self.field, FastField):  # colour only where it is seen
                field = SplitField(
                    self._contracted_trunk if self.contracted else self.field.trunk,
                    self.field.colour,
                )
            rgb, acc, dep, count = render_terminated(
                o,
                d,
                near,
                far,
                self.grid,
                self.step,
                field,
                s.early_stop_eps,
                segment=RENDER_SEGMENT,
                spacing=sp,
            )
            return RenderResult(
                composite_to_world(composite_from_sums(rgb, acc, dep, bg), self.box),
                None,
                count / max(n, 1),
            )
        if s.early_stop_eps > 0 and (not train or s.early_stop_in_training):
            p = march_terminated(
                o,
                d,
                near,
                far,
                self.grid,
                self.step,
                generator,
                jitter,
                density,
                s.early_stop_eps,
                spacing=sp,
            )
        else:
            p = march(o, d, near, far, self.grid, self.step, generator, jitter, sp)
        bg = self.bg_model(d) if self.bg_model is not None else fixed_background(self)
        if len(p.t) == 0:
            zeros = torch.zeros(n, 1, device=o.device)
            rgb = (
                bg.expand(n, 3) if bg is not None else torch.zeros(n, 3, device=o.device)
            ) + 0.0 * sum(q.sum() for q in self.field.parameters())
            comp = Composite(rgb, zeros, zeros, zeros)
            return RenderResult(composite_to_world(comp, self.box), None, 0.0)
        x = o[p.ray_ids] + p.t[:, None] * d[p.ray_ids]
        out = field(x, d[p.ray_ids])
        w = weights_from_density_packed(out.sigma[:, 0], p.dt, p.ray_ids)
        comp = composite_packed(w.weights, out.rgb, p.t, p.ray_ids, n, bg)
        # mip-NeRF 360's distortion loss pulls each ray's weights into one surface (an undecided
        # auto: off)
        reg = None
        if train and s.distortion == "on" and s.distortion_weight > 0:
            reg = (
                s.distortion_weight
                * distortion_loss_packed(w.weights, p.s, p.dt, p.ray_ids, n).mean()
            )
        return RenderResult(composite_to_world(comp, self.box), None, len(p.t) / max(n, 1), reg)
