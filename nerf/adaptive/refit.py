"""Refit the scene box to the object once the fast field has found it (once per run).

A box from the data (the cameras' common frustum, the near/far cube, a loose visual hull) can be
much larger than the object. After a short warm-up :func:`maybe_refit` shrinks the box to the
occupied cells the views do not see through, and the model restarts there with capacity re-decided
for the new box (docs/decisions.md#nerf-box-refit).

When (:func:`settled`): after at least ``min_updates`` occupancy updates, once the occupied fraction
is below half and changes by less than ``tol`` (relative) between consecutive updates, or after
``max_updates``.

Which cells (:func:`kept_cells`), in the occupancy grid's own ``r^3`` cells over the cube around the
box (index ``i + r (j + r k)``, ``x`` fastest, as :class:`nerf.models.fast.OccupancyGrid`):

* *occupied* in the grid (density above its threshold, dilated by a cell), and inside the box;
* seen empty by fewer than ``max_empty`` of the views that see it. Each training view is rendered
  small: depth ``D`` along each unit ray (``inf`` where the opacity is below
  :data:`OPACITY_THROUGH`), then the minimum over each pixel's 3x3 neighbourhood; a view sees a cell
  empty when its centre ``x_c`` projects inside the image, in front of the camera, and
  ``|x_c - eye| + rho < D (1 - tol)``, ``rho`` the cell's half-diagonal;
* seen (centre inside the image) by at least ``min_seen`` of the views.

The new box is the kept cells' bounding box (whole cells) grown by ``margin_cells`` cells and by the
data's padding fraction, clipped to the old box; it is used only when its longest side is below
``min_gain`` of the old one.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from nerf.adaptive.resolve import resolve_config
from nerf.components.rays import render_view
from nerf.data.bounds import project
from nerf.engine import rundir
from nerf.engine.optim import build_optimiser
from nerf.engine.session import RefitState, Run
from nerf.engine.step import small_factor
from nerf.models.registry import make_model
from nerf.types import SceneBox, box_side
from pipeline.core.conventions import Pinhole

log = logging.getLogger(__name__)

# a rendered pixel below this opacity shows no surface: its ray leaves the box
OPACITY_THROUGH = 0.2


def settled(
    history: tuple[float, ...],
    tol: float = 0.05,
    min_updates: int = 6,
    max_updates: int = 16,
    max_fraction: float = 0.5,
) -> bool:
    """The occupied fraction, below ``max_fraction`` (a grid still mostly occupied has not started
    to find the object), changed by less than ``tol`` (relative) over the last update, after
    ``min_updates`` updates; or ``max_updates`` updates have passed."""
    if len(history) >= max_updates:
        return True
    if len(history) < min_updates or history[-1] > max_fraction:
        return False
    a, b = history[-2:]
    return abs(b - a) <= tol * max(a, 1e-9)


def grid_cell_centres(res: int, centre: np.ndarray, scale: float) -> tuple[np.ndarray, float]:
    """``([res^3, 3] world centres, half-diagonal)`` of the occupancy grid's cells over the cube
    ``centre +- scale`` (index ``i + res (j + res k)``)."""
    idx = np.arange(res**3)
    ijk = np.stack([idx % res, (idx // res) % res, idx // (res * res)], -1).astype(np.float64)
    x = centre + ((ijk + 0.5) / res * 2.0 - 1.0) * scale
    return x, float(np.sqrt(3.0) * scale / res)


def cells_in_box(centres: np.ndarray, half_cell: float, lo, hi) -> np.ndarray:
    """``[n]`` bool: the cells (centre +- ``half_cell`` per axis) that overlap the box
    ``[lo, hi]``."""
    return np.all(
        (centres + half_cell > np.asarray(lo)) & (centres - half_cell < np.asarray(hi)), axis=1
    )


def surface_depth(depth: np.ndarray, opacity: np.ndarray) -> np.ndarray:
    """``[h, w]`` the nearest rendered surface around each pixel: ``depth`` where ``opacity`` shows
    one (``inf`` where it does not), minimum over the 3x3 neighbourhood."""
    d = np.where((opacity >= OPACITY_THROUGH) & np.isfinite(depth), depth, np.inf)
    p = np.pad(d, 1, mode="edge")
    h, w = d.shape
    return np.min([p[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)


def seen_empty(
    centres: np.ndarray,
    rho: float,
    pose: np.ndarray,
    cam: Pinhole,
    surface: np.ndarray,
    tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """``([n] bool, [n] bool)``: the cells one view sees in front of its rendered surface (module
    docstring), and those it sees at all (centre in front of the camera, inside the image).

    Args: ``pose`` OpenGL camera-to-world ``[4, 4]``; ``surface`` ``[h, w]`` from
    :func:`surface_depth`.
    """
    u, v, z = project(centres, pose, cam)
    inside = (z > 1e-9) & (u >= 0) & (u < cam.w) & (v >= 0) & (v < cam.h)
    out = np.zeros(len(centres), bool)
    if not inside.any():
        return out, inside
    ui = np.clip(u[inside].astype(np.int64), 0, cam.w - 1)
    vi = np.clip(v[inside].astype(np.int64), 0, cam.h - 1)
    dist = np.linalg.norm(centres[inside] - pose[:3, 3], axis=1)
    out[inside] = dist + rho < surface[vi, ui] * (1.0 - tol)
    return out, inside


def kept_cells(
    occupied: np.ndarray,
    centres: np.ndarray,
    rho: float,
    in_box: np.ndarray,
    views: list[tuple[np.ndarray, Pinhole, np.ndarray]],
    max_empty: float = 0.3,
    min_seen: float = 0.5,
) -> np.ndarray:
    """``[n]`` bool: occupied cells inside the box, seen by ``min_seen`` of the views, fewer than
    ``max_empty`` of which see them empty (module docstring).

    Args:
        occupied: ``[n]`` the occupancy grid's occupied cells.
        views: per training view ``(pose [4, 4], camera, surface [h, w])``.
    """
    keep = occupied & in_box
    empty = np.zeros(len(centres), np.int64)
    seen = np.zeros(len(centres), np.int64)
    idx = np.flatnonzero(keep)
    for pose, cam, surface in views:
        e, s = seen_empty(centres[idx], rho, pose, cam, surface)
        empty[idx] += e
        seen[idx] += s
    return keep & (seen >= min_seen * len(views)) & (empty < max_empty * np.maximum(seen, 1))


def refitted_box(
    kept: np.ndarray,
    centres: np.ndarray,
    half_cell: float,
    lo,
    hi,
    padding: float,
    margin_cells: int = 1,
    min_gain: float = 0.85,
) -> tuple[tuple, tuple] | None:
    """``(lo, hi)`` of the kept cells grown by ``margin_cells`` cells and ``padding`` of their
    extent, clipped to the old box; ``None`` when nothing is kept or the longest side would not fall
    below ``min_gain`` of the old one."""
    if not kept.any():
        return None
    c = centres[kept]
    new_lo, new_hi = c.min(0) - half_cell, c.max(0) + half_cell
    grow = margin_cells * 2 * half_cell + padding * (new_hi - new_lo)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    new_lo, new_hi = np.maximum(new_lo - grow, lo), np.minimum(new_hi + grow, hi)
    if box_side(new_lo, new_hi) >= min_gain * box_side(lo, hi):
        return None
    return tuple(new_lo.tolist()), tuple(new_hi.tolist())


# --- the refit during training ------------------------------------------------------------


# training views are rendered at most this many pixels per side to find the surfaces
REFIT_VIEW_SIDE = 48


NO_REFIT = {
    "aabb": "the dataset's aabb is trusted",
    "checkpoint": "the run keeps the box it was trained in",
    "refit": "the box was refitted already",
}


def maybe_refit(run: Run) -> None:
    """After an occupancy update: once the occupied fraction settles, shrink the box to the object
    and restart the model there with capacity re-decided for the new box -- once per run (module
    docstring)."""
    grid = run.model.occupancy_grid()
    if (
        run.refit.done
        or not run.cfg.sampling.box_refit
        or grid is None
        or int(grid.updates) <= len(run.refit.history)
    ):
        return
    history = run.refit.history + (grid.occupied_fraction(),)
    why_not = NO_REFIT.get(run.data.box_source)
    if run.cfg.data.background == "learned":
        why_not = (
            "the environment is visible (learned background): the box also holds what the field "
            "paints of it"
        )
    if run.cfg.sampling.contraction == "on":
        why_not = (
            "the space outside the box is contracted: the grid holds the scene out to infinity, "
            "and the box only says where space stops being linear"
        )
    if why_not:
        run.refit = RefitState(history, True)
        _record_refit(run, None, f"no refit: {why_not}", 0.0)
        return
    if not settled(history):
        run.refit = RefitState(history, False)
        return
    t0 = time.perf_counter()
    new, why = refit_box(run)
    run.refit = RefitState(history, True)
    seconds = time.perf_counter() - t0
    old = run.data.box
    reason = (
        f"at step {run.step} (occupied fraction {history[-1]:.1%} after {len(history)} updates): "
        f"{why}; box side {box_side(old.lo, old.hi):.3g}"
        + (f" -> {box_side(new.lo, new.hi):.3g}" if new else " kept")
        + f" ({seconds:.1f} s)"
    )
    if new is None:
        _record_refit(run, None, reason, seconds)
        return
    run.data = dataclasses.replace(run.data, box=new, box_source="refit", box_reason=reason)
    run.cfg, decisions = resolve_config(run.base_cfg, run.data, run.meta.get("decisions", []))
    torch.manual_seed(run.cfg.train.seed + 1)
    run.model = make_model(run.cfg, run.data.box, run.data.background).to(run.device)
    run.model.train()
    # the images' transforms carry over
    run.opt = build_optimiser(run.cfg, run.model, run.appearance)
    rundir.write_config(run.run_dir, run.cfg)
    carried = [
        d for d in run.meta.get("decisions", []) if d.get("name") in rundir.CARRIED_DECISIONS
    ]
    run.meta = {
        **run.meta,
        "decisions": decisions + carried,
        "box": {"lo": new.lo, "hi": new.hi},
        "n_params": sum(p.numel() for p in run.model.parameters()),
    }
    _record_refit(run, new, reason, seconds, before=old)


def refit_box(run: Run) -> tuple[SceneBox | None, str]:
    """The refitted box of ``run`` (or ``None``) and what was measured (see
    :mod:`nerf.adaptive.refit`)."""
    grid, box, padding = run.model.occupancy_grid(), run.data.box, run.cfg.data.box_padding
    centres, rho = grid_cell_centres(grid.res, box.centre.numpy(), box.scale)
    half = box.scale / grid.res
    in_box = cells_in_box(centres, half, box.lo, box.hi)
    occupied = grid.occupied.cpu().numpy()
    views = training_surfaces(run)
    kept = kept_cells(occupied, centres, rho, in_box, views)
    found = refitted_box(kept, centres, half, box.lo, box.hi, padding)
    what = (
        f"{int(kept.sum())} of {int((occupied & in_box).sum())} occupied cells are not seen empty "
        f"by {len(views)} training views"
    )
    return (None if found is None else SceneBox(*found)), what


def training_surfaces(
    run: Run, max_side: int = REFIT_VIEW_SIDE
) -> list[tuple[np.ndarray, Pinhole, np.ndarray]]:
    """Per training view ``(pose, small camera, [h, w] surface depth)`` rendered at most
    ``max_side`` px."""
    views, t = run.data.splits["train"], run.cfg.train
    out = []
    run.model.eval()
    with torch.no_grad():
        for cam, pose in zip(views.cams, views.poses):  # cameras only: the images are not needed
            small = cam.downscaled(small_factor(cam, max_side))
            r = render_view(run.model, pose, small, t.chunk_rays, run.autocast)
            out.append((pose, small, surface_depth(r["depth"].numpy(), r["opacity"].numpy())))
    run.model.train()
    return out


def _record_refit(
    run: Run, new: SceneBox | None, reason: str, seconds: float, before: SceneBox | None = None
) -> None:
    """The refit (or why there was none) as a decision in meta.json and the log."""
    old = before or run.data.box
    entry = {
        "name": "box_refit",
        "value": new is not None,
        "reason": reason,
        "step": run.step,
        "seconds": round(seconds, 3),
        "before": {"lo": list(old.lo), "hi": list(old.hi)},
    }
    if new is not None:
        entry["after"] = {"lo": list(new.lo), "hi": list(new.hi)}
    run.meta = {**run.meta, "decisions": [*run.meta.get("decisions", []), entry]}
    rundir.write_meta(run.run_dir, run.meta)
    log.info("decision: box_refit = %s (%s)", new is not None, reason)
