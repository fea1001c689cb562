"""What the training cameras see of a sampled density: depth through the grid, seen points, groups.

Notation. The density grid holds world densities ``sigma`` (1 / world length) at
``x_ijk = lo + h (i, j, k)`` (:mod:`nerf.export.mesh`), trilinear in between. A ray
``x(t) = o + t d`` (``d`` unit, ``t`` a world distance: ``ray_t``) has the optical depth
``tau(t) = int_0^t sigma(x(s)) ds`` and the transmittance ``T(t) = exp(-tau(t))``. Its *median
depth* is where half of the light has stopped (:func:`median_depth`)::

    tau(t_half) = ln 2,          T(t_half) = 1/2                                          (1)

(``inf`` where the ray never gets there), its opacity ``1 - T`` there (or where it leaves the
grid). A surface point ``p`` at z-depth ``z`` (along the optical axis) is *seen* by a view when its
pixel is opaque (opacity >= :data:`nerf.inference.OPACITY_FOR_DEPTH`) and ``|z - z_half| <=
tolerance`` there, ``z_half`` the z-depth of ``t_half`` (:func:`seen_counts`): the median depth
lies on the surface the image shows, so what hides behind it (the inside of a closed object) and
what no pixel stops at (a fog) are not seen.

Groups (:func:`group_labels`): the connected components of a mesh, with those whose vertices come
within ``gap`` of each other merged (one group per connected region of the voxels of side ``gap``
holding a vertex): a surface broken by small holes is one group, a floater away from it another.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from nerf.inference import OPACITY_FOR_DEPTH
from pipeline.core.conventions import pixel_rays_opengl, project_opengl, z_from_ray_t

LN2 = math.log(2.0)
BLOCK = 4  # samples per side of the blocks a ray's march starts after while they are empty


class RayDepth(NamedTuple):
    ray_t: np.ndarray  # [n] Eq. (1) median depth along the unit ray (world units; inf: never)
    # [n] 1 - T where the march stopped, at t_half or where the ray leaves the grid: at least 1/2
    # exactly where ray_t is finite
    opacity: np.ndarray


class MarchGrid(NamedTuple):
    sigma: torch.Tensor  # [nx, ny, nz] float32 world density
    occupied: torch.Tensor  # [bx, by, bz] bool: some lookup in the block exceeds ``empty``
    lo: np.ndarray  # [3] world position of sample (0, 0, 0)
    spacing: float  # h


class DepthView(NamedTuple):
    pose: np.ndarray  # [4, 4] OpenGL world_from_cam
    cam: object  # Pinhole
    ray_t: np.ndarray  # [h, w] median depth along the unit pixel rays (world units; inf: none)
    opacity: np.ndarray  # [h, w]


def ray_box(
    origins: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``([n] t_in, [n] t_out)``: where the rays enter and leave the box ``[lo, hi]`` (slab test;
    ``t_in`` clamped at 0, ``t_out <= t_in`` where a ray misses it)."""
    d = np.where(np.abs(directions) < 1e-12, 1e-12, directions)
    ta, tb = (lo - origins) / d, (hi - origins) / d
    return np.maximum(np.minimum(ta, tb).max(1), 0.0), np.maximum(ta, tb).min(1)


def block_max(sigma: np.ndarray, block: int = BLOCK) -> torch.Tensor:
    """``[bx, by, bz]`` the largest sample a trilinear lookup in block ``b`` can use: the max over
    samples ``block * b .. block * (b + 1)`` on each axis (the grid padded with zeros)."""
    s = torch.from_numpy(np.ascontiguousarray(sigma, np.float32))
    nb = [max(1, -(-(n - 1) // block)) for n in s.shape]
    pad = [block * b + 1 - n for b, n in zip(nb, s.shape)]
    s = F.pad(s, (0, pad[2], 0, pad[1], 0, pad[0]))
    return F.max_pool3d(s[None, None], block + 1, block)[0, 0]


def trilinear(sigma: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``[p]`` the grid ``[nx, ny, nz]`` at the fractional sample indices ``u`` ``[p, 3]`` (0
    outside)."""
    n = torch.tensor(sigma.shape, dtype=u.dtype)
    g = (u / (n - 1) * 2 - 1).flip(-1)  # grid_sample wants (z, y, x) for a [x, y, z] volume
    return F.grid_sample(sigma[None, None], g[None, None, None], align_corners=True).reshape(-1)


def march_grid(sigma: np.ndarray, lo: np.ndarray, spacing: float, empty: float) -> MarchGrid:
    """The grid ``sigma`` ``[nx, ny, nz]`` (sample 0 at ``lo``, spacing ``h``) ready for
    :func:`median_depth`, which starts each ray at its first block of :data:`BLOCK` samples where
    the density somewhere exceeds ``empty`` (each step skipped would add at most ``empty h`` to
    ``tau``)."""
    s = torch.from_numpy(np.ascontiguousarray(sigma, np.float32))
    return MarchGrid(s, block_max(sigma) > empty, np.asarray(lo, np.float64), float(spacing))


def _block_index(g: MarchGrid, u: torch.Tensor) -> torch.Tensor:
    """``[...]`` the flat index of the block holding each sample index ``u`` ``[..., 3]``."""
    nb = g.occupied.shape
    b = (u / BLOCK).floor().long()
    b = [b[..., i].clamp(0, nb[i] - 1) for i in range(3)]
    return (b[0] * nb[1] + b[1]) * nb[2] + b[2]


def _first_step(g: MarchGrid, u0: torch.Tensor, du: torch.Tensor, n_steps: torch.Tensor):
    """``[r]`` a step no later than the first whose midpoint lies in an occupied block (the number
    of steps where none does): sampled every 2 steps against the occupied blocks grown by one, which
    no segment of the ray through an occupied block escapes."""
    grown = F.max_pool3d(g.occupied[None, None].float(), 3, 1, 1)[0, 0].reshape(-1) > 0
    k = torch.arange(0, int(n_steps.max()) + 2, 2)  # [c]
    u = u0[:, None] + k[None, :, None] * du[:, None]  # [r, c, 3]
    near = grown[_block_index(g, u)] & (k[None] < n_steps[:, None] + 2)
    first = torch.where(near.any(1), k[near.double().argmax(1)] - 2, n_steps.long())
    return first.clamp_min(0)


def _march_segment(g: MarchGrid, u0: torch.Tensor, du: torch.Tensor, steps: torch.Tensor):
    """``[r, s]`` the optical depth of each step (length ``h``) at the step midpoints
    ``u0 + steps du`` (sample indices; ``steps`` ``[r, s]``, negative: outside the ray's span)."""
    u = u0[:, None] + steps.clamp_min(0)[..., None] * du[:, None]  # [r, s, 3]
    sig = trilinear(g.sigma, u.reshape(-1, 3)).reshape(steps.shape)
    return torch.where(steps >= 0, sig * g.spacing, 0.0)


@torch.no_grad()
def median_depth(
    g: MarchGrid,
    origins: np.ndarray,
    directions: np.ndarray,
    chunk: int = 1 << 12,
    segment: int = 32,
) -> RayDepth:
    """Eq. (1) along each ray through the grid (:func:`march_grid`), marched in steps of ``h``
    (midpoint rule, ``tau`` linear within a step) from its first block with density
    (:func:`march_grid`), ``segment`` steps at a time until it reaches ``ln 2`` or leaves.

    Args:
        origins, directions: ``[n, 3]`` world; the directions unit.
    """
    top = g.lo + g.spacing * (np.array(g.sigma.shape) - 1)
    t_in, t_out = ray_box(origins, directions, g.lo, top)
    ray_t, opacity = np.full(len(origins), np.inf), np.zeros(len(origins))
    hit = np.flatnonzero(t_out > t_in)
    for i in range(0, len(hit), chunk):
        idx = hit[i : i + chunk]
        a = torch.from_numpy(t_in[idx])
        n_steps = torch.from_numpy(np.ceil((t_out[idx] - t_in[idx]) / g.spacing))  # [r]
        du = torch.from_numpy(directions[idx]).float()  # [r, 3] per step of h, in samples
        u0 = (
            torch.from_numpy(origins[idx] - g.lo) / g.spacing
            + (a[:, None] + 0.5 * g.spacing) * torch.from_numpy(directions[idx]) / g.spacing
        ).float()
        tau0 = torch.zeros(len(idx), dtype=torch.float64)
        t_half = torch.full((len(idx),), torch.inf, dtype=torch.float64)
        start = _first_step(g, u0, du, n_steps)  # [r]
        done = start >= n_steps
        for k0 in range(0, int(n_steps.max()), segment):
            act = torch.nonzero(~done & (start + k0 < n_steps))[:, 0]
            if len(act) == 0:
                break
            steps = start[act, None] + k0 + torch.arange(segment)[None]  # [r, s]
            steps = torch.where(steps < n_steps[act, None], steps, -1)
            d_tau = _march_segment(g, u0[act], du[act], steps).double()
            tau = tau0[act, None] + torch.cumsum(d_tau, 1)  # [r, s] at each step's far edge
            crossed = tau >= LN2
            j = crossed.double().argmax(1)  # the first step that reaches ln 2
            tau_hi = tau.gather(1, j[:, None])[:, 0]
            tau_lo = tau_hi - d_tau.gather(1, j[:, None])[:, 0]
            frac = ((LN2 - tau_lo) / (tau_hi - tau_lo).clamp_min(1e-300)).clamp(0, 1)
            stop = crossed.any(1)
            t_at = a[act] + g.spacing * (start[act] + k0 + j + frac)
            t_half[act[stop]] = t_at[stop]
            done[act[stop]] = True
            tau0[act] = torch.where(stop, tau_hi, tau[:, -1])
        ray_t[idx] = t_half.numpy()
        opacity[idx] = (1 - torch.exp(-tau0)).numpy()
    return RayDepth(ray_t, opacity)


def depth_view(g: MarchGrid, pose: np.ndarray, cam) -> DepthView:
    """The median depth (Eq. 1) of every pixel of one camera (``pose``: OpenGL world_from_cam)."""
    rays = pixel_rays_opengl(pose, cam)
    d = median_depth(g, rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3))
    return DepthView(pose, cam, d.ray_t.reshape(cam.h, cam.w), d.opacity.reshape(cam.h, cam.w))


def seen_in_view(points: np.ndarray, view, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """``([q] index, [q] flat pixel)``: the ``points`` ``[n, 3]`` one view sees (module docstring;
    ``view``: a :class:`DepthView` or anything with its fields) and the pixel each lands in."""
    uv, z = project_opengl(points, view.pose, view.cam)
    col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    idx = np.flatnonzero(
        (z > 0) & (col >= 0) & (row >= 0) & (col < view.cam.w) & (row < view.cam.h)
    )
    pix = row[idx].astype(np.int64) * view.cam.w + col[idx].astype(np.int64)
    z_half = z_from_ray_t(view.ray_t, view.cam).reshape(-1)[pix]
    opaque = view.opacity.reshape(-1)[pix] >= OPACITY_FOR_DEPTH
    seen = opaque & (np.abs(z[idx] - z_half) <= tolerance)
    return idx[seen], pix[seen]


def seen_counts(points: np.ndarray, views, tolerance: float) -> np.ndarray:
    """``[n]`` how many of ``views`` see each of ``points`` ``[n, 3]`` (module docstring)."""
    count = np.zeros(len(points), np.int64)
    for v in views:
        count[seen_in_view(points, v, tolerance)[0]] += 1
    return count


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[m]`` the area of each triangle."""
    tri = vertices[faces]  # [m, 3, 3]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def component_labels(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """``[n_faces]`` the connected component (shared vertices) of every face, numbered from 0."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(adj, directed=False)
    return vertex_label[faces[:, 0]]


def group_labels(vertices: np.ndarray, faces: np.ndarray, gap: float) -> np.ndarray:
    """``[m]`` the group of each face (module docstring), numbered from 0; ``gap <= 0``: the
    connected components. A component's edges must be shorter than ``gap`` (a marching-cubes
    mesh's are below ``sqrt(2) h``) for its vertices to fall into one region of voxels."""
    if gap <= 0 or len(faces) == 0:
        return component_labels(len(vertices), faces)
    from scipy import ndimage

    used = np.unique(faces)
    cell = np.floor((vertices[used] - vertices[used].min(0)) / gap).astype(np.int64)
    occupied = np.zeros(cell.max(0) + 1, bool)
    occupied[tuple(cell.T)] = True
    region, _ = ndimage.label(occupied, np.ones((3, 3, 3), bool))  # 26-connected
    vertex_region = np.zeros(len(vertices), np.int64)
    vertex_region[used] = region[tuple(cell.T)]
    _, labels = np.unique(vertex_region[faces[:, 0]], return_inverse=True)
    return labels.reshape(-1)
