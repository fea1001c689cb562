"""Scene bounds from the images themselves: the silhouettes' visual hull, the cameras' frustum.

Notation: a voxel grid of ``r^3`` cells over an axis-aligned box ``[lo, hi]``; cell centres
``x_c`` with half-size ``h`` (per axis). Cameras are OpenGL camera-to-world matrices with pinhole
intrinsics (``pipeline.core.conventions``); ``u, v`` are pixel coordinates (column, row), ``z`` the
depth along the optical axis.

Visual hull (Laurentini 1994, :func:`visual_hull`): a point of the object projects inside the
object's silhouette in every view that sees it. A cell survives view ``k`` when it reaches behind
the camera or its footprint leaves the image (the view cannot rule it out here), or when its
footprint (:func:`cell_footprints`) contains at least one silhouette pixel (``alpha > alpha_min``,
counted from a summed-area table in four lookups); and it must be *seen* (its centre in front of
the camera and inside the image) by at least ``min_seen`` of the views, since a silhouette's cone
reaches to infinity. Carving runs coarse to fine.

Limits: a part of the object that leaves the frame in more than ``1 - min_seen`` of the views is
seen too rarely and would be cut; the loader therefore does not carve when silhouettes touch the
image border in more than that fraction of the views (:func:`leaves_frame`). Geometry no view
shows (behind the object in every view that frames it) stays inside: the hull is the largest
shape the silhouettes allow.

Common frustum (:func:`common_frustum`): without silhouettes, a cell is kept when at least
``min_fraction`` of the cameras see its centre inside the image and in front of the camera; the
box of those cells is the region the images can say anything about.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pipeline.core.conventions import Pinhole


class Box(NamedTuple):
    lo: np.ndarray  # [3] world
    hi: np.ndarray  # [3] world

    @property
    def side(self) -> float:
        """The longest side."""
        return float(np.max(self.hi - self.lo))

    def padded(self, frac: float) -> "Box":
        pad = frac * (self.hi - self.lo)
        return Box(self.lo - pad, self.hi + pad)


class Carving(NamedTuple):
    # bounding box of the surviving cells (cell extents included); None: nothing survived
    box: Box | None
    occupied: np.ndarray  # [fine, fine, fine] bool, the fine grid's survivors (x, y, z index order)
    grid_box: Box  # the box the fine grid spans
    n_views: int


def cell_centres(box: Box, res: int) -> tuple[np.ndarray, np.ndarray]:
    """``([res^3, 3] centres, [3] half-size)`` of a ``res^3`` grid over ``box``.

    x-major: cell ``(i, j, k)`` has index ``i*r*r + j*r + k``.
    """
    half = (box.hi - box.lo) / (2 * res)
    axes = [box.lo[a] + (2 * np.arange(res) + 1) * half[a] for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g, half


def project(
    points: np.ndarray, world_from_cam: np.ndarray, cam: Pinhole
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u, v, z)``, each ``[n]``: pixel coordinates and z-depth of world points in an OpenGL
    camera."""
    r = world_from_cam[:3, :3]
    p = (points - world_from_cam[:3, 3]) @ r  # camera coordinates, [n, 3]
    z = -p[:, 2]
    safe_z = np.where(z > 1e-9, z, 1.0)
    return cam.fl_x * p[:, 0] / safe_z + cam.cx, -cam.fl_y * p[:, 1] / safe_z + cam.cy, z


def summed_area(mask: np.ndarray) -> np.ndarray:
    """``[h + 1, w + 1]`` inclusive prefix sums of ``mask [h, w]`` (a leading row and column of
    0)."""
    s = np.zeros((mask.shape[0] + 1, mask.shape[1] + 1), np.int64)
    s[1:, 1:] = np.cumsum(np.cumsum(mask, 0, dtype=np.int64), 1)
    return s


def cell_footprints(
    centres: np.ndarray,
    half: np.ndarray,
    world_from_cam: np.ndarray,
    cam: Pinhole,
    dilate_px: int = 0,
) -> tuple[np.ndarray, ...]:
    """Per cell, a pixel rectangle that holds its whole projection, and whether it reaches behind
    the camera.

    A cell lies in the ball of radius ``rho = |half|`` around its centre, and the ball in the cube
    ``[x +- rho] x [y +- rho] x [z +- rho]`` aligned with the camera axes (``x, y, z`` the centre in
    camera coordinates, ``z`` the depth). Over that cube ``u = fl_x x' / z' + cx`` is monotone in
    each coordinate, so its extremes are at ``(x +- rho) / (z +- rho)``; the same for ``v``. The
    rectangle is grown by one pixel for the rounding, and by ``dilate_px`` more where the cameras
    themselves are uncertain (recovered poses). Returns ``(u0, u1, v0, v1, behind)``, each
    ``[n]``: the rectangle ``[u0, u1) x [v0, v1)`` and ``behind`` (``z - rho <= 0``).
    """
    # [n, 3] camera coordinates (OpenGL)
    p = (centres - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    rho = float(np.linalg.norm(half))
    z = -p[:, 2]
    behind = z - rho <= 1e-9
    zs = np.stack([z - rho, z + rho])  # [2, n]
    zs = np.where(zs > 1e-9, zs, 1e-9)
    xs = np.stack([p[:, 0] - rho, p[:, 0] + rho])
    ys = np.stack([-p[:, 1] - rho, -p[:, 1] + rho])  # image rows grow downwards
    u = cam.fl_x * (xs[:, None] / zs[None]).reshape(4, -1) + cam.cx  # [4, n]
    v = cam.fl_y * (ys[:, None] / zs[None]).reshape(4, -1) + cam.cy
    g = 1 + dilate_px
    return (
        np.floor(u.min(0)) - g,
        np.ceil(u.max(0)) + g,
        np.floor(v.min(0)) - g,
        np.ceil(v.max(0)) + g,
        behind,
    )


def survives_view(
    centres: np.ndarray,
    half: np.ndarray,
    world_from_cam: np.ndarray,
    cam: Pinhole,
    sat: np.ndarray,
    dilate_px: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``([n] bool, [n] bool)``: the cells that view cannot carve away, and those it sees
    (centre in front of the camera and inside the image)."""
    u0, u1, v0, v1, behind = cell_footprints(centres, half, world_from_cam, cam, dilate_px)
    leaves = (u0 < 0) | (v0 < 0) | (u1 > cam.w) | (v1 > cam.h)
    judged = ~behind & ~leaves
    keep = ~judged  # behind the camera or partly outside the image: this view says nothing
    if judged.any():
        a0, a1 = u0[judged].astype(np.int64), u1[judged].astype(np.int64)
        b0, b1 = v0[judged].astype(np.int64), v1[judged].astype(np.int64)
        count = sat[b1, a1] - sat[b0, a1] - sat[b1, a0] + sat[b0, a0]
        keep[judged] = count > 0
    uc, vc, zc = project(centres, world_from_cam, cam)
    seen = (zc > 1e-9) & (uc >= 0) & (uc <= cam.w) & (vc >= 0) & (vc <= cam.h)
    return keep, seen


def carve(
    box: Box,
    alphas: np.ndarray,
    poses: np.ndarray,
    cams: list[Pinhole],
    res: int,
    alpha_min: float = 0.05,
    min_seen: float = 0.75,
    dilate_px: int = 0,
) -> np.ndarray:
    """``[res^3]`` bool survivors of a ``res^3`` grid over ``box`` carved by every silhouette.

    A survivor must also be seen (centre inside the image) by at least a fraction ``min_seen`` of
    the views: a silhouette's cone reaches to infinity, and a cell that few views see is constrained
    by too few of them to be told apart from the object.

    Args:
        alphas: ``[n, h, w]`` coverage in [0, 1] (alpha channel or mask) of each view.
        poses: ``[n, 4, 4]`` OpenGL camera-to-world.
    """
    centres, half = cell_centres(box, res)
    keep = np.ones(len(centres), bool)
    seen = np.zeros(len(centres), np.int64)
    for alpha, pose, cam in zip(alphas, poses, cams):
        idx = np.flatnonzero(keep)  # carved cells stay carved: only the survivors are projected
        if idx.size == 0:
            break
        keep[idx], in_view = survives_view(
            centres[idx], half, pose, cam, summed_area(alpha > alpha_min), dilate_px
        )
        seen[idx] += in_view
    return keep & (seen >= max(1, int(np.ceil(min_seen * len(poses) - 1e-9))))


def leaves_frame(alphas: np.ndarray, alpha_min: float = 0.05) -> np.ndarray:
    """``[n]`` bool: the views whose silhouette touches the image border (the object leaves the
    frame)."""
    a = alphas > alpha_min
    return a[:, 0, :].any(1) | a[:, -1, :].any(1) | a[:, :, 0].any(1) | a[:, :, -1].any(1)


def occupied_box(occupied: np.ndarray, box: Box, res: int) -> Box | None:
    """Bounding box (whole cells) of the ``True`` cells of a flat ``[res^3]`` grid over ``box``."""
    occ = occupied.reshape(res, res, res)
    if not occ.any():
        return None
    cell = (box.hi - box.lo) / res
    lo_idx = np.array(
        [np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a)))[0] for a in range(3)]
    )
    hi_idx = np.array(
        [np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a)))[-1] for a in range(3)]
    )
    return Box(box.lo + lo_idx * cell, box.lo + (hi_idx + 1) * cell)


def visual_hull(
    search: Box,
    alphas: np.ndarray,
    poses: np.ndarray,
    cams: list[Pinhole],
    coarse: int = 48,
    fine: int = 96,
    alpha_min: float = 0.05,
    min_seen: float = 0.75,
    dilate_px: int = 0,
) -> Carving:
    """Carve ``search`` coarse to fine with every silhouette; the survivors' bounding box.

    The fine pass runs over the coarse survivors' box grown by one coarse cell, so nothing the
    coarse pass kept can be cut by the change of grid.
    """
    keep = carve(search, alphas, poses, cams, coarse, alpha_min, min_seen, dilate_px)
    first = occupied_box(keep, search, coarse)
    if first is None:
        return Carving(None, np.zeros((fine,) * 3, bool), search, len(poses))
    cell = (search.hi - search.lo) / coarse
    grid_box = Box(first.lo - cell, first.hi + cell)
    keep = carve(grid_box, alphas, poses, cams, fine, alpha_min, min_seen, dilate_px)
    return Carving(
        occupied_box(keep, grid_box, fine), keep.reshape((fine,) * 3), grid_box, len(poses)
    )


def common_frustum(
    search: Box, poses: np.ndarray, cams: list[Pinhole], res: int = 64, min_fraction: float = 2 / 3
) -> Box | None:
    """The box of the cells that at least ``min_fraction`` of the cameras see in front of them, in
    the image."""
    centres, _ = cell_centres(search, res)
    seen = np.zeros(len(centres), np.int64)
    for pose, cam in zip(poses, cams):
        u, v, z = project(centres, pose, cam)
        seen += (z > 1e-9) & (u >= 0) & (u <= cam.w) & (v >= 0) & (v <= cam.h)
    need = int(np.ceil(min_fraction * len(poses) - 1e-9))
    return occupied_box(seen >= need, search, res)


def search_box(poses: np.ndarray, far: float) -> Box:
    """A box that holds everything within ``far`` of any camera: the cameras' bounding box grown
    by ``far``."""
    eyes = poses[:, :3, 3]
    return Box(eyes.min(0) - far, eyes.max(0) + far)
