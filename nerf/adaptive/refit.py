"""Refit the scene box to the object once the fast field has found it (once per run).

A box from the data (the cameras' common frustum, the near/far cube, a loose visual hull) can be
much larger than the object; the hash grid, the occupancy grid and the marching steps are then spent
on empty space. After a short warm-up the field has found the coarse geometry, and the box shrinks
to it: the trainer then re-decides capacity for the new box and restarts the model there.

When (:func:`settled`): after at least ``min_updates`` occupancy updates, once the occupied fraction
is below half and changes by less than ``tol`` (relative) between consecutive updates, or after
``max_updates``.

Which cells (:func:`kept_cells`), in the occupancy grid's own ``r^3`` cells over the cube around the
box (index ``i + r (j + r k)``, ``x`` fastest, as :class:`nerf.models.fast.OccupancyGrid`):

* *occupied* in the grid (density above its threshold, dilated by a cell), and inside the box;
* not *seen empty*: every training view is rendered small (depth ``D`` along each unit ray and
  opacity ``A``); a cell is seen empty by a view when its centre projects inside the image, in front
  of the camera, and lies in front of the rendered surface there, ``|x_c - eye| + rho < D (1 - tol)``
  with ``rho`` the cell's half-diagonal (a pixel with ``A < OPACITY_THROUGH`` has ``D = inf``: the ray
  leaves the box). ``D`` is the minimum over the pixel's 3x3 neighbourhood, so a cell beside a
  silhouette edge counts as behind it. A cell that at least ``max_empty`` (30 %) of the views that
  see it see empty is free space (a floater, or the density an immature field leaves near the box's
  walls): free space around an object is seen empty by most views, while a cell of a surface the
  young field has not yet sharpened is misjudged by a few grazing views only. A cell inside the
  object or behind it in every view is never seen empty and stays.
* seen by at least ``min_seen`` (half) of the views (centre in the image): the corners of a box
  from the frustum are seen by a few views only, and too few views cannot tell them from an object.

This is the visual hull with the field's rendered depth in place of the silhouettes: geometry the
images show is in front of no training view's surface, so it is never cut; the interior and the far
side of an object are behind the surface in every view, so they stay too.

The new box is the kept cells' bounding box (whole cells) grown by ``margin_cells`` cells and by the
data's padding fraction, clipped to the old box; it is used only when its longest side is below
``min_gain`` of the old one (smaller gains do not repay the restart).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nerf.data.bounds import project
from pipeline.core.conventions import Pinhole

OPACITY_THROUGH = (
    0.2  # a rendered pixel below this opacity shows no surface: its ray leaves the box
)


@dataclass(frozen=True)
class RefitState:
    """What the trainer keeps between occupancy updates (and in checkpoints)."""

    history: tuple[float, ...] = ()  # occupied fraction after each update so far
    done: bool = False  # the box was refitted, or the refit was decided against

    def to_json(self) -> dict:
        return {"history": list(self.history), "done": self.done}

    @staticmethod
    def from_json(d: dict | None) -> "RefitState":
        return (
            RefitState()
            if not d
            else RefitState(tuple(float(x) for x in d["history"]), bool(d["done"]))
        )


def settled(
    history: tuple[float, ...],
    tol: float = 0.05,
    min_updates: int = 6,
    max_updates: int = 16,
    max_fraction: float = 0.5,
) -> bool:
    """The occupied fraction, below ``max_fraction`` (a grid still mostly occupied has not started to
    find the object), changed by less than ``tol`` (relative) over the last update, after
    ``min_updates`` updates; or ``max_updates`` updates have passed."""
    if len(history) >= max_updates:
        return True
    if len(history) < min_updates or history[-1] > max_fraction:
        return False
    a, b = history[-2:]
    return abs(b - a) <= tol * max(a, 1e-9)


def side(lo, hi) -> float:
    """The longest side of the box ``[lo, hi]``."""
    return float(np.max(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))


def grid_cell_centres(res: int, centre: np.ndarray, scale: float) -> tuple[np.ndarray, float]:
    """``([res^3, 3] world centres, half-diagonal)`` of the occupancy grid's cells over the cube
    ``centre +- scale`` (index ``i + res (j + res k)``)."""
    idx = np.arange(res**3)
    ijk = np.stack([idx % res, (idx // res) % res, idx // (res * res)], -1).astype(np.float64)
    x = centre + ((ijk + 0.5) / res * 2.0 - 1.0) * scale
    return x, float(np.sqrt(3.0) * scale / res)


def cells_in_box(centres: np.ndarray, half_cell: float, lo, hi) -> np.ndarray:
    """``[n]`` bool: the cells (centre +- ``half_cell`` per axis) that overlap the box ``[lo, hi]``."""
    return np.all(
        (centres + half_cell > np.asarray(lo)) & (centres - half_cell < np.asarray(hi)), axis=1
    )


def surface_depth(depth: np.ndarray, opacity: np.ndarray) -> np.ndarray:
    """``[h, w]`` the nearest rendered surface around each pixel: ``depth`` where ``opacity`` shows one
    (``inf`` where it does not), minimum over the 3x3 neighbourhood."""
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

    Args: ``pose`` OpenGL camera-to-world ``[4, 4]``; ``surface`` ``[h, w]`` from :func:`surface_depth`.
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
    """``(lo, hi)`` of the kept cells grown by ``margin_cells`` cells and ``padding`` of their extent,
    clipped to the old box; ``None`` when nothing is kept or the longest side would not fall below
    ``min_gain`` of the old one."""
    if not kept.any():
        return None
    c = centres[kept]
    new_lo, new_hi = c.min(0) - half_cell, c.max(0) + half_cell
    grow = margin_cells * 2 * half_cell + padding * (new_hi - new_lo)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    new_lo, new_hi = np.maximum(new_lo - grow, lo), np.minimum(new_hi + grow, hi)
    if side(new_lo, new_hi) >= min_gain * side(lo, hi):
        return None
    return tuple(new_lo.tolist()), tuple(new_hi.tolist())
