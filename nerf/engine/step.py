"""One optimisation step, its loss, and the validation PSNR of one view.

Colours are linear RGB ``[n, 3]``; the squared error may be taken in sRGB (``loss_space``); PSNR is
always of linear RGB.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from nerf import config as C
from nerf.components.appearance import AppearanceTransforms
from nerf.components.colour import opponent_from_rgb, srgb_from_linear_tensor
from nerf.components.rays import render_view
from nerf.data.loader import Views, downscale_image
from nerf.models.vanilla import NerfModel
from nerf.types import RayBatch
from pipeline.core.conventions import Pinhole
from pipeline.core.errors import ConfigError, NerflabError
from pipeline.core.metrics import psnr_from_mse


class NonFiniteError(NerflabError, RuntimeError):
    """A loss or gradient became NaN/inf; the step was not applied."""


@dataclass
class StepResult:
    loss: float  # coarse + fine MSE of the step
    psnr: float  # of the final (fine) estimate, linear RGB
    lr: float  # learning rate the step used
    # field evaluations per ray, all networks (what a step's cost follows)
    samples_per_ray: float = float("nan")


def lr_at(step: int, t: C.TrainConfig, seconds: float | None = None) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` at ``lr_decay_steps`` (the paper's schedule),
    or at the end of the ``minutes`` budget with ``lr_schedule = "time"`` (``seconds``: training
    time so far)."""
    if t.lr_schedule == "time" and t.minutes and seconds is not None:
        frac = min(seconds / (t.minutes * 60.0), 1.0)
    else:
        frac = step / t.lr_decay_steps
    return t.lr * (t.lr_final / t.lr) ** frac


def train_step(
    model: NerfModel,
    opt: torch.optim.Optimizer,
    rays: RayBatch,
    target: torch.Tensor,
    generator: torch.Generator,
    lr: float,
    autocast: Callable | None,
    appearance: AppearanceTransforms | None = None,
    image_ids: torch.Tensor | None = None,
    appearance_reg: float = 0.0,
    loss_space: str = "linear",
    chroma_weight: float = 1.0,
    depth_rays: RayBatch | None = None,
    depth_weight: float = 0.0,
) -> StepResult:
    """One optimisation step; raises :class:`NonFiniteError` (weights untouched) on NaN/inf.

    ``target``: ``[n, 3]`` linear RGB of the ``n`` rays. ``appearance``: per-image colour transforms
    applied to the rendered colour of rays from training images ``image_ids`` ``[n]``, their
    distance from identity weighted by ``appearance_reg`` in the loss
    (:mod:`nerf.components.appearance`). ``loss_space``: the squared error is taken in ``"linear"``
    RGB or in ``"srgb"`` (:mod:`nerf.components.colour`), its chroma weighted by ``chroma_weight``
    (:func:`colour_loss`); the PSNR returned is linear either way. ``depth_rays``: rays with a
    known depth (:mod:`nerf.data.sparse_depth`), rendered in the same pass as ``rays`` (one
    forward and backward), their model's depth loss weighted by ``depth_weight``.
    """
    if target.shape[0] == 0:
        raise ConfigError(
            "the batch holds 0 rays (batch size 0): the loss of an empty batch is not a number; "
            "use 1 or more rays per step"
        )
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    ctx = autocast() if autocast is not None else contextlib.nullcontext()
    n = target.shape[0]
    with_depth = depth_rays is not None and depth_weight > 0
    with ctx:
        r = model(joined(rays, depth_rays) if with_depth else rays, generator=generator, train=True)

    def seen(rgb: torch.Tensor) -> torch.Tensor:  # the colour the training image's camera recorded
        return rgb.float()[:n] if appearance is None else appearance(rgb.float()[:n], image_ids)

    pred_f = seen(r.fine.rgb)
    mse_f = torch.mean((pred_f - target) ** 2)  # linear: what the step reports as its PSNR
    plain = loss_space == "linear" and chroma_weight == 1.0
    loss = mse_f if plain else colour_loss(pred_f, target, loss_space, chroma_weight)
    if r.coarse is not None:
        loss = loss + colour_loss(seen(r.coarse.rgb), target, loss_space, chroma_weight)
    if r.regulariser is not None:
        loss = loss + r.regulariser.float()
    if appearance is not None:
        loss = loss + appearance_reg * appearance.regulariser()
    if with_depth and r.depth_loss is not None:
        loss = loss + depth_weight * r.depth_loss.float()
    if not torch.isfinite(loss):
        raise NonFiniteError(
            f"loss is {loss.item()} (non-finite); the step was not applied. Check the data for "
            "NaN pixels or poses, or lower the learning rate"
        )
    loss.backward()
    params = list(model.named_parameters()) + (
        []
        if appearance is None
        else [(f"appearance.{n}", p) for n, p in appearance.named_parameters()]
    )
    bad = non_finite_gradients(params)
    if bad:
        opt.zero_grad(set_to_none=True)
        raise NonFiniteError(f"non-finite gradients in {bad[:3]}; the step was not applied")
    opt.step()
    return StepResult(loss.item(), psnr_from_mse(mse_f.item()), lr, float(r.n_samples))


def joined(rays: RayBatch, depth_rays: RayBatch) -> RayBatch:
    """``rays`` (no depth known) followed by ``depth_rays`` as one batch: depths NaN for the first,
    radii only when both have them."""
    none = torch.full((len(rays.origins),), float("nan"), device=rays.origins.device)
    radii = (
        None
        if rays.radii is None or depth_rays.radii is None
        else torch.cat([rays.radii, depth_rays.radii])
    )
    return RayBatch(
        torch.cat([rays.origins, depth_rays.origins]),
        torch.cat([rays.dirs, depth_rays.dirs]),
        radii,
        torch.cat([none, depth_rays.depth]),
        torch.cat([none, depth_rays.depth_std]),
    )


def colour_loss(
    pred: torch.Tensor, target: torch.Tensor, loss_space: str, chroma_weight: float = 1.0
) -> torch.Tensor:
    """Mean squared error of ``[n, 3]`` linear colours, taken in ``"linear"`` RGB or in ``"srgb"``
    (:mod:`nerf.components.colour`).

    ``chroma_weight`` != 1 weights the two chroma components of the residual (in the orthonormal
    opponent basis, :func:`nerf.components.colour.opponent_from_rgb`) against its luminance; 1 is
    the plain RGB error."""
    if loss_space == "srgb":
        pred, target = srgb_from_linear_tensor(pred), srgb_from_linear_tensor(target)
    if chroma_weight == 1.0:
        return torch.mean((pred - target) ** 2)
    r2 = opponent_from_rgb(pred - target) ** 2  # [n, 3] (Y, C1, C2)
    return torch.mean(r2[:, 0] + chroma_weight * (r2[:, 1] + r2[:, 2])) / 3.0


def non_finite_gradients(params: list[tuple[str, torch.nn.Parameter]]) -> list[str]:
    """Names of the parameters whose gradient holds a NaN or inf. One sum per gradient first (a NaN
    or inf anywhere makes its sum non-finite; one read, no mask): only when a sum is not finite are
    the elements inspected (a sum can overflow where every element is finite, which is then no
    error)."""
    with_grad = [(n, p.grad) for n, p in params if p.grad is not None]
    if not with_grad or bool(
        torch.isfinite(torch.stack([g.sum() for _, g in with_grad]).float()).all()
    ):
        return []
    return [n for n, g in with_grad if not torch.isfinite(g).all()]


def small_factor(cam: Pinhole, max_side: int) -> int:
    """The box-downscale factor that brings ``cam`` to at most ``max_side`` pixels per side."""
    return max(1, math.ceil(max(cam.w, cam.h) / max_side))


def small_view(views: Views, i: int, max_side: int) -> tuple[np.ndarray, Pinhole, np.ndarray]:
    """View ``i`` box-downscaled to at most ``max_side`` pixels per side: (image, camera, pose)."""
    k = small_factor(views.cams[i], max_side)
    return downscale_image(views.images[i], k), views.cams[i].downscaled(k), views.poses[i]


def evaluate(
    model: NerfModel, views: Views, index: int, max_side: int, chunk: int, autocast=None
) -> float:
    """PSNR (linear RGB) of one held-out view rendered at most ``max_side`` pixels per side."""
    img, cam, pose = small_view(views, index, max_side)
    out = render_view(model, pose, cam, chunk, autocast)
    mse = float(torch.mean((out["rgb"] - torch.from_numpy(img)) ** 2))
    return psnr_from_mse(mse)
