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

Footprints (``HashGridFieldConfig.footprint`` on, rays with ``radii``): each sample's is
``t * radii / 2`` per axis (contracted: times :func:`~nerf.components.contraction.grid_scale`).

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

import torch
from torch import Tensor

from nerf.components.background import BackgroundModel, EnvironmentTexture
from nerf.components.contraction import grid_coords, grid_scale, ray_spacing
from nerf.components.occupancy import (
    RENDER_SEGMENT,
    OccupancyGrid,
    SplitField,
    footprint_std,
    march_terminated,
    render_terminated,
)
from nerf.components.volume import (
    Composite,
    composite_from_sums,
    composite_packed,
    distortion_loss_packed,
    sparse_depth_loss_packed,
    weights_from_density_packed,
)
from nerf.config import HashGridFieldConfig, SamplingConfig
from nerf.fields.hashgrid import FastField
from nerf.fields.mlp import FieldOutput
from nerf.models.base import RadianceModel, TrainingCallback
from nerf.models.vanilla import (
    RenderResult,
    composite_to_world,
    fixed_background,
    normalise_rays,
    register_background,
)
from nerf.types import RayBatch, SceneBox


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
        self.footprint = field_cfg.footprint == "on"  # an unresolved auto is off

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
        if s.hierarchical:
            self.grid.update_every_n_steps(
                step, self.field.density, generator, s.occupancy_update_every, s.occupancy_warmup
            )

    def _contracted_field(self, x: Tensor, d: Tensor, std: Tensor | None = None) -> FieldOutput:
        return self.field(grid_coords(x), d, None if std is None else std * grid_scale(x))

    def _contracted_density(self, x: Tensor, std: Tensor | None = None) -> Tensor:
        return self.field.density(grid_coords(x), None if std is None else std * grid_scale(x))

    def _contracted_trunk(self, x: Tensor, std: Tensor | None = None) -> Tensor:
        return self.field.trunk(grid_coords(x), None if std is None else std * grid_scale(x))

    def forward(
        self, rays: RayBatch, generator: torch.Generator | None = None, train: bool = False
    ) -> RenderResult:
        o, d, near, far = normalise_rays(rays, self.box)
        n = o.shape[0]
        s = self.sampling
        radii = rays.radii if self.footprint else None  # [n] or None: points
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
                radii=radii,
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
                radii=radii,
            )
        else:
            p = self.grid.sampling(o, d, near, far, self.step, generator, jitter, sp)
        bg = self.bg_model(d) if self.bg_model is not None else fixed_background(self)
        if len(p.t) == 0:
            zeros = torch.zeros(n, 1, device=o.device)
            rgb = (
                bg.expand(n, 3) if bg is not None else torch.zeros(n, 3, device=o.device)
            ) + 0.0 * sum(q.sum() for q in self.field.parameters())
            comp = Composite(rgb, zeros, zeros, zeros)
            return RenderResult(composite_to_world(comp, self.box), None, 0.0)
        x = o[p.ray_ids] + p.t[:, None] * d[p.ray_ids]
        if radii is None:
            out = field(x, d[p.ray_ids])
        else:
            out = field(x, d[p.ray_ids], footprint_std(p.t, radii[p.ray_ids]))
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
        dl = None
        if train and rays.depth is not None:
            # rays of unknown depth (NaN) stay out; the uncertainty no finer than the march step:
            # the window must hold a sample
            known = torch.isfinite(rays.depth)
            depth = torch.where(known, rays.depth, 0.0) / self.box.scale
            std = torch.where(known, rays.depth_std / self.box.scale, 1.0).clamp_min(self.step)
            per_ray = sparse_depth_loss_packed(w.weights, p.t, p.ray_ids, depth, std)
            dl = per_ray[known].mean() if known.any() else None
        return RenderResult(composite_to_world(comp, self.box), None, len(p.t) / max(n, 1), reg, dl)
