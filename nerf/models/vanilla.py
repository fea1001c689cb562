"""The paper's model: rays rendered through radiance fields by sampling
(:mod:`nerf.components.samplers`) and quadrature (:mod:`nerf.components.volume`).

Frames: world rays ``o + t d`` (unit ``d``) are mapped into the *normalised scene box*
``x_n = (x - centre) / scale`` in which the padded AABB fits ``[-1, 1]^3``; ``t_n = t / scale``.
Fields and densities live in that normalised frame, so the same network and the same optical
depths describe a scene of size 1e-3 or 1e4. Depths are returned in world units.

Fields are called ``field(x, d)`` at the sample points. A field with ``integrates_frustums``
(mip-NeRF's IPE, :class:`nerf.fields.mlp.NerfMLP`) is called ``field(x, d, var)``: ``x`` the mean
and ``var`` the diagonal variance of the Gaussian of each sample's interval ``[s_i, e_i]``
(:func:`nerf.components.volume.intervals_from_samples`) in the ray's cone of radius
``radii * t_n`` (:func:`nerf.components.frustum.conical_frustum_gaussian`). The radii need no
rescaling: the footprint is ``r t = (r t_n) scale``. Rays without radii (``RayBatch.radii`` None)
take radius 0: the variance along the ray only.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import Tensor, nn

from nerf.components.frustum import conical_frustum_gaussian
from nerf.components.samplers import ray_aabb, sample_pdf, stratified_samples
from nerf.components.volume import (
    Composite,
    composite,
    intervals_from_samples,
    weights_from_density,
)
from nerf.config import SamplingConfig
from nerf.fields.mlp import FieldOutput
from nerf.models.base import RadianceModel
from nerf.types import RayBatch, SceneBox

Field = Callable[[Tensor, Tensor], FieldOutput]


class RenderResult(NamedTuple):
    fine: Composite  # the final estimate (the coarse one when sampling is not hierarchical)
    coarse: Composite | None  # the coarse network's estimate (hierarchical only)
    # samples evaluated per ray, all networks (a mean over the rays when they differ)
    n_samples: float
    # training only: a loss term the model adds to the photometric loss (already weighted; the fast
    # model's distortion loss), None when it has none
    regulariser: Tensor | None = None
    # training rays with a known depth (RayBatch.depth): the mean sparse-depth loss
    # (nerf.components.volume.sparse_depth_loss_packed, not weighted), None otherwise
    depth_loss: Tensor | None = None


def normalise_rays(rays: RayBatch, box: SceneBox) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Normalised origins, dirs and the box's ``near, far`` (``[n, 1]``, normalised units)."""
    c = box.centre
    o = ((rays.origins.double() - c.to(rays.origins.device)) / box.scale).float()
    lo = ((torch.tensor(box.lo, dtype=torch.float64) - c) / box.scale).float().to(o.device)
    hi = ((torch.tensor(box.hi, dtype=torch.float64) - c) / box.scale).float().to(o.device)
    b = ray_aabb(o, rays.dirs, lo, hi)
    return o, rays.dirs, b.near, b.far


def _evaluate(
    field: Field,
    o: Tensor,  # [n, 3] normalised
    d: Tensor,  # [n, 3] unit
    t: Tensor,  # [n, N] sorted t_n
    starts: Tensor,  # [n, N] the samples' intervals
    ends: Tensor,  # [n, N]
    radii: Tensor | None,  # [n] cone radius per unit t; None: radius 0
) -> FieldOutput:
    """The field at the samples, or (``integrates_frustums``) over their intervals' frustums."""
    n, m = t.shape
    if getattr(field, "integrates_frustums", False):
        r = radii[:, None] if radii is not None else torch.zeros_like(t[:, :1])  # [n, 1]
        g = conical_frustum_gaussian(d[:, None, :], starts, ends, r.to(t))
        x = o[:, None, :] + g.mean  # [n, N, 3]
        dd = d[:, None, :].expand_as(x)
        out = field(x.reshape(-1, 3), dd.reshape(-1, 3), g.var.reshape(-1, 3))
    else:
        x = o[:, None, :] + t[..., None] * d[:, None, :]  # [n, N, 3]
        dd = d[:, None, :].expand_as(x)
        out = field(x.reshape(-1, 3), dd.reshape(-1, 3))
    return FieldOutput(out.rgb.reshape(n, m, 3), out.sigma.reshape(n, m))


def _composite(
    field_out: FieldOutput, t: Tensor, starts: Tensor, ends: Tensor, bg: Tensor | None
) -> tuple[Composite, Tensor]:
    w = weights_from_density(field_out.sigma, starts, ends)
    return composite(w.weights, field_out.rgb, t, bg), w.weights


def render_rays(
    coarse: Field,
    fine: Field | None,
    rays: RayBatch,
    box: SceneBox,
    cfg: SamplingConfig,
    background: Tensor | None,
    generator: torch.Generator | None,
    train: bool,
) -> RenderResult:
    """Coarse stratified samples, then (hierarchical) ``n_fine`` more from the coarse weights.

    The fine network is evaluated at all ``n_coarse + n_fine`` samples, sorted (paper Sec. 5.2).
    ``train`` enables stratified jitter and random inverse-CDF samples; rendering is deterministic.
    Fields with ``integrates_frustums`` see each sample's frustum in the cone of ``rays.radii``
    (module docstring).
    """
    o, d, near, far = normalise_rays(rays, box)
    perturb = train and cfg.perturb
    t_c = stratified_samples(near, far, cfg.n_coarse, generator, perturb)
    starts, ends = intervals_from_samples(t_c, near, far)
    out_c = _evaluate(coarse, o, d, t_c, starts, ends, rays.radii)
    comp_c, w_c = _composite(out_c, t_c, starts, ends, background)
    if not cfg.hierarchical or fine is None:
        return RenderResult(composite_to_world(comp_c, box), None, float(cfg.n_coarse))
    edges = torch.cat([starts, ends[:, -1:]], -1)
    t_f = sample_pdf(edges, w_c, cfg.n_fine, generator, perturb)
    t_all = torch.sort(torch.cat([t_c, t_f], -1), -1).values
    starts_f, ends_f = intervals_from_samples(t_all, near, far)
    out_f = _evaluate(fine, o, d, t_all, starts_f, ends_f, rays.radii)
    comp_f, _ = _composite(out_f, t_all, starts_f, ends_f, background)
    return RenderResult(
        composite_to_world(comp_f, box),
        composite_to_world(comp_c, box),
        float(cfg.n_coarse * 2 + cfg.n_fine),
    )


def composite_to_world(c: Composite, box: SceneBox) -> Composite:
    """Depths of a composite rendered in the box's normalised frame, in world units."""
    return Composite(c.rgb, c.opacity, c.depth * box.scale, c.depth_unnormalised * box.scale)


def register_background(module: nn.Module, background: tuple[float, float, float] | None) -> None:
    """Give a model its constant background: buffer ``background`` (black when ``None``, kept in the
    checkpoint under that name) and ``has_background`` (whether anything lies behind the volume)."""
    module.register_buffer(
        "background", torch.tensor(background if background is not None else (0.0, 0.0, 0.0))
    )
    module.has_background = background is not None


def fixed_background(module: nn.Module) -> Tensor | None:
    """``[3]`` the colour registered by :func:`register_background`, or ``None``."""
    return module.background if module.has_background else None


class NerfModel(RadianceModel):
    """Coarse (+ fine) fields, the scene box and the background: everything needed to render."""

    def __init__(
        self,
        coarse: nn.Module,
        fine: nn.Module | None,
        box: SceneBox,
        sampling: SamplingConfig,
        background: tuple[float, float, float] | None,
    ):
        super().__init__()
        self.coarse = coarse
        self.fine = fine
        self.box = box
        self.sampling = sampling
        register_background(self, background)

    def _final_field(self) -> nn.Module:
        return self.fine if self.fine is not None else self.coarse

    def density_fn(self, occupancy: bool = True) -> Callable[[Tensor], Tensor]:
        """The fine network's density (the coarse one's without hierarchy); it does not depend on
        the view direction, which is fixed. There is no occupancy grid: ``occupancy`` changes
        nothing."""
        field = self._final_field()

        def density(x: Tensor) -> Tensor:  # [n, 3] normalised -> [n]
            d = torch.zeros_like(x)
            d[:, 2] = 1.0
            return field(x, d).sigma.reshape(-1).float()

        return density

    def colour_field(self) -> Callable[[Tensor, Tensor], FieldOutput]:
        return self._final_field()

    def forward(
        self, rays: RayBatch, generator: torch.Generator | None = None, train: bool = False
    ) -> RenderResult:
        return render_rays(
            self.coarse,
            self.fine,
            rays,
            self.box,
            self.sampling,
            fixed_background(self),
            generator,
            train,
        )
