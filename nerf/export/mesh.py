"""Geometry out of a trained radiance field: density grid, iso-surface, vertex colours, points.

Notation. ``x`` is a world position in the run's frame (its cameras' frame: the dataset's, or the
pose stage's reconstruction). The fields live in the normalised box ``x_n = (x - c) / s``
(:class:`nerf.types.SceneBox`) with a density ``sigma_n`` per normalised length; this module
reports *world* densities ``sigma = sigma_n / s``, so that the optical depth ``sigma * length`` of
a segment is the same in either frame.

Grid (:func:`sample_density`): samples at ``x_ijk = lo + h (i, j, k)``, one spacing ``h`` on every
axis, one slab at a time (memory: the grid, ``4 res^3`` bytes, plus one chunk); the hash-grid
model's density times its occupancy grid (what never renders is not geometry). Level ``"auto"``: a
ray crossing one cell has opacity ``1 - exp(-sigma h)`` (:mod:`nerf.components.volume`), one half
at (docs/decisions.md#nerf-mesh-iso-level)::

    sigma_iso = ln 2 / h                                                         (1)

Surface (:func:`surface_from_grid`): marching cubes (Lewiner et al. 2003) at the level, normals out
of the dense side; then only the faces whose three vertices a training view sees (on the surface
its median depth through the grid shows, :mod:`nerf.export.visibility`: the inside of a closed
object and what renders transparent are dropped), and only the groups holding a share of that area
(small floaters dropped); what was dropped and why goes to the export's record. Vertex colours by
:attr:`ExportConfig.colour`. Points (:func:`export_points`): the expected depth ``o + t d`` of every
training pixel with opacity >= :data:`nerf.inference.OPACITY_FOR_DEPTH`, its image's colour.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

from nerf.components.rays import render_view
from nerf.components.volume import weights_from_density
from nerf.data.loader import Views, load_dataset
from nerf.engine.rundir import read_meta
from nerf.export.visibility import (
    DepthView,
    depth_view,
    face_areas,
    group_labels,
    march_grid,
    seen_counts,
    seen_in_view,
)
from nerf.inference import OPACITY_FOR_DEPTH, OpenRun
from nerf.types import SceneBox
from pipeline.core.conventions import pixel_rays_opengl, project_opengl
from pipeline.core.errors import NerflabError
from pipeline.core.machine import check_memory

log = logging.getLogger(__name__)

# called with the number of units just done (points, vertices, views)
Progress = Callable[[int], None]
ColourMode = Literal["normal", "views", "none"]
KeepMode = Literal["seen", "all"]
# the median-depth march starts each ray past the blocks whose density stays below this fraction
# of the level
EMPTY_FRACTION = 1e-4
MAX_RESOLUTION = 1 << 20  # samples per side: far beyond any memory (the check refuses far less)
# bounds reaching further than this many box sides from the run's box centre are refused: a grid
# over them holds the scene in a few cells at any affordable resolution, or misses it
MAX_BOUNDS_RATIO = 100.0
# memory of the export (grid_memory_bytes): the float32 grid and the zero-padded copy the
# median-depth march takes of it; a surface of four faces per cell of the box's six sides, at this
# many bytes a face (vertices, normals, faces, labels of the pieces: 230-270 measured on exports at
# 96 and 256); a clean surface has far fewer faces, the noisy field of a 20-step run 7 a side cell
GRID_BYTES_PER_SAMPLE = 8
SURFACE_FACES_PER_SIDE_CELL = 4
SURFACE_BYTES_PER_FACE = 300
CHUNK_BYTES_PER_POINT = 256  # one chunk of points through the density field


class ExportError(NerflabError, ValueError):
    pass


class DensityGrid(NamedTuple):
    sigma: np.ndarray  # [nx, ny, nz] float32 world density (1 / world length) at the samples
    lo: np.ndarray  # [3] world position of sample (0, 0, 0)
    spacing: float  # h, world distance between neighbouring samples (every axis)


class SurfaceMesh(NamedTuple):
    vertices: np.ndarray  # [n, 3] float64 world
    faces: np.ndarray  # [m, 3] int64, counter-clockwise seen from outside
    normals: np.ndarray  # [n, 3] float64 unit, pointing out of the dense side
    colours: np.ndarray | None  # [n, 3] linear RGB in [0, 1], or None


class PointCloud(NamedTuple):
    points: np.ndarray  # [n, 3] float64 world
    colours: np.ndarray  # [n, 3] linear RGB in [0, 1]


# --------------------------------------------------------------------------------------------
# Density on a grid


def auto_level(spacing: float) -> float:
    """Eq. (1): the world density at which one cell of side ``spacing`` has opacity 1/2,
    ``ln 2 / h``."""
    if not spacing > 0:
        raise ExportError(f"the grid spacing must be positive, got {spacing}")
    return math.log(2.0) / spacing


def grid_shape(
    lo: np.ndarray, hi: np.ndarray, resolution: int
) -> tuple[tuple[int, int, int], float]:
    """``((nx, ny, nz), h)``: ``resolution`` samples along the longest side of ``[lo, hi]``, the
    same spacing ``h`` on the others (at least 2 samples per axis).

    Raises:
        ExportError: a resolution outside ``[2, MAX_RESOLUTION]``, or a box whose extent is not
            finite and positive on every axis.
    """
    if not 2 <= resolution <= MAX_RESOLUTION:
        raise ExportError(
            f"the grid needs 2 to {MAX_RESOLUTION} samples per side, got {resolution}; "
            "choose a resolution in that range"
        )
    ext = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    if not (np.all(np.isfinite(ext)) and np.all(ext > 0)):
        raise ExportError(
            "the export box must have a finite, positive extent on every axis, "
            f"got lo {list(lo)} hi {list(hi)}"
        )
    h = float(ext.max()) / (resolution - 1)
    shape = tuple(int(max(2, math.floor(e / h + 1e-6) + 1)) for e in ext)
    return shape, h


def grid_memory_bytes(shape: tuple[int, int, int], chunk: int) -> int:
    """Estimated peak memory of exporting a grid of ``shape`` (see :data:`GRID_BYTES_PER_SAMPLE`
    and the constants after it): the grid and its padded copy, a surface as large as the box's
    six sides, one chunk of points."""
    nx, ny, nz = shape
    side_cells = 2 * (nx * ny + ny * nz + nz * nx)
    return (
        GRID_BYTES_PER_SAMPLE * nx * ny * nz
        + SURFACE_FACES_PER_SIDE_CELL * SURFACE_BYTES_PER_FACE * side_cells
        + CHUNK_BYTES_PER_POINT * chunk
    )


@torch.no_grad()
def sample_density(
    density: Callable[[Tensor], Tensor],
    box: SceneBox,
    lo: np.ndarray,
    hi: np.ndarray,
    resolution: int,
    chunk: int = 1 << 18,
    device: torch.device | str = "cpu",
    autocast: Callable | None = None,
    progress: Progress | None = None,
) -> DensityGrid:
    """The world density (see module docstring) on the grid of :func:`grid_shape` over ``[lo, hi]``.

    Args:
        density: ``[n, 3] -> [n]`` normalised points to ``sigma_n`` (a model's
            :meth:`~nerf.models.base.RadianceModel.density_fn`).
        box: the model's box (its map to the normalised frame).
        lo, hi: ``[3]`` world corners of the exported region.
        progress: called with the number of points evaluated after each chunk.
    """
    (nx, ny, nz), h = grid_shape(lo, hi, resolution)
    lo = np.asarray(lo, np.float64)
    centre, scale = box.centre.numpy(), box.scale
    out = np.empty((nx, ny, nz), np.float32)
    ys = lo[1] + h * np.arange(ny)
    zs = lo[2] + h * np.arange(nz)
    yz = np.stack(np.meshgrid(ys, zs, indexing="ij"), -1).reshape(-1, 2)  # [ny nz, 2]
    planes = max(1, chunk // len(yz))  # x-planes per slab
    for i0 in range(0, nx, planes):
        xs = lo[0] + h * np.arange(i0, min(nx, i0 + planes))
        pts = np.concatenate([np.repeat(xs, len(yz))[:, None], np.tile(yz, (len(xs), 1))], 1)
        pts_n = torch.from_numpy(((pts - centre) / scale).astype(np.float32)).to(device)
        vals = []
        for j in range(0, len(pts_n), chunk):
            if autocast is not None:
                with autocast():
                    s = density(pts_n[j : j + chunk])
            else:
                s = density(pts_n[j : j + chunk])
            vals.append(torch.nan_to_num(s.float(), nan=0.0, posinf=3.0e38).cpu())
            if progress is not None:
                progress(len(vals[-1]))
        out[i0 : i0 + len(xs)] = (torch.cat(vals).numpy() / scale).reshape(len(xs), ny, nz)
    return DensityGrid(out, lo, h)


# --------------------------------------------------------------------------------------------
# The surface


def extract_surface(grid: DensityGrid, level: float) -> SurfaceMesh:
    """Marching cubes of ``grid.sigma`` at ``level`` (world density); normals point out of the
    dense side."""
    from skimage.measure import marching_cubes

    s = grid.sigma
    lo_v, hi_v = float(np.min(s)), float(np.max(s))
    if not lo_v < level < hi_v:
        raise ExportError(
            f"the density never crosses the iso-level {level:.4g} inside the box (it ranges over "
            f"[{lo_v:.4g}, {hi_v:.4g}] per unit length): no surface; choose another level"
        )
    v, f, n, _ = marching_cubes(
        s,
        level=level,
        spacing=(grid.spacing,) * 3,
        gradient_direction="descent",
        allow_degenerate=False,
    )
    v = v.astype(np.float64) + grid.lo
    # skimage orders the faces clockwise seen down the normal it returns; make them
    # counter-clockwise
    f = f[:, ::-1].astype(np.int64)
    n = n.astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return SurfaceMesh(v, np.ascontiguousarray(f), n, None)


def submesh(mesh: SurfaceMesh, keep: np.ndarray) -> SurfaceMesh:
    """The faces where ``keep`` ``[m]`` (bool) is set, unused vertices dropped."""
    faces = mesh.faces[keep]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    cols = mesh.colours[used] if mesh.colours is not None else None
    return SurfaceMesh(mesh.vertices[used], remap[faces], mesh.normals[used], cols)


def keep_largest(mesh: SurfaceMesh, n: int, gap: float = 0.0) -> SurfaceMesh:
    """The ``n`` groups (:func:`nerf.export.visibility.group_labels`; ``gap = 0``: connected
    components) with most faces (``n <= 0``: all), unused vertices dropped."""
    if n <= 0 or len(mesh.faces) == 0:
        return mesh
    label = group_labels(mesh.vertices, mesh.faces, gap)
    keep = np.argsort(-np.bincount(label), kind="stable")[:n]
    return submesh(mesh, np.isin(label, keep))


def keep_share(mesh: SurfaceMesh, share: float, gap: float) -> tuple[SurfaceMesh, dict]:
    """The largest groups (``gap``: :func:`nerf.export.visibility.group_labels`) that together hold
    at least ``share`` of the mesh's area -- as many as the data needs, the rest at most
    ``1 - share`` of it -- and what was dropped."""
    if len(mesh.faces) == 0:
        return mesh, {"groups": 0, "kept": 0, "faces_dropped": 0, "area_dropped": 0.0}
    label = group_labels(mesh.vertices, mesh.faces, gap)
    area = np.bincount(label, face_areas(mesh.vertices, mesh.faces))  # [n_groups]
    order = np.argsort(-area, kind="stable")
    held = np.cumsum(area[order]) / max(float(area.sum()), 1e-300)
    n = int(np.searchsorted(held, share - 1e-12)) + 1  # the first prefix holding ``share``
    keep = np.isin(label, order[:n])
    return submesh(mesh, keep), {
        "groups": len(area),
        "kept": min(n, len(area)),
        "faces_dropped": int((~keep).sum()),
        "area_dropped": float(1 - held[min(n, len(area)) - 1]),
    }


# --------------------------------------------------------------------------------------------
# Colours and points


@torch.no_grad()
def colours_along_normals(
    model: torch.nn.Module,
    vertices: np.ndarray,
    normals: np.ndarray,
    offset: float,
    chunk: int = 1 << 16,
    n_samples: int = 8,
    autocast: Callable | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """``[n, 3]`` the colour seen looking down ``-normal`` at each vertex: the segment from
    ``v + offset n`` to ``v - offset n`` (world units) in ``n_samples`` equal intervals, composited
    with Eq. 3 of the paper (:func:`nerf.components.volume.weights_from_density`) and divided by its
    opacity -- the rendering of that ray without what lies beyond the segment; the field's colour at
    ``v`` where the segment is transparent."""
    field = model.colour_field()
    dev = model.background.device
    box = model.box
    centre = box.centre.numpy()
    edges = torch.linspace(0.0, 2 * offset / box.scale, n_samples + 1, device=dev)  # normalised
    starts, ends = edges[:-1], edges[1:]
    mid = 0.5 * (starts + ends)
    out = []
    per = max(1, chunk // n_samples)
    for i in range(0, len(vertices), per):
        o = torch.from_numpy(
            ((vertices[i : i + per] + offset * normals[i : i + per] - centre) / box.scale).astype(
                np.float32
            )
        ).to(dev)
        d = torch.from_numpy((-normals[i : i + per]).astype(np.float32)).to(dev)
        x = o[:, None] + mid[None, :, None] * d[:, None]  # [q, S, 3]
        dd = d[:, None].expand_as(x)
        if autocast is not None:
            with autocast():
                f = field(x.reshape(-1, 3), dd.reshape(-1, 3))
        else:
            f = field(x.reshape(-1, 3), dd.reshape(-1, 3))
        rgb, sigma = (
            f.rgb.float().reshape(len(o), n_samples, 3),
            f.sigma.float().reshape(len(o), n_samples),
        )
        # [q, S]
        w = weights_from_density(sigma, starts.expand_as(sigma), ends.expand_as(sigma)).weights
        acc = w.sum(-1, keepdim=True)
        col = torch.where(
            acc > 1e-3, (w[..., None] * rgb).sum(1) / acc.clamp_min(1e-3), rgb[:, n_samples // 2]
        )
        out.append(col.clamp(0.0, 1.0).cpu())
        if progress is not None:
            progress(len(o))
    return torch.cat(out).numpy().astype(np.float64) if out else np.zeros((0, 3))


class RenderedView(NamedTuple):
    image: np.ndarray  # [h, w, 3] the training image (linear, over the run's background)
    pose: np.ndarray  # [4, 4] OpenGL world_from_cam
    cam: object  # Pinhole
    opacity: np.ndarray  # [h, w]
    ray_t: np.ndarray  # [h, w] expected termination distance along the unit ray (world units)


def training_views(run_dir: Path, cfg, why: str) -> Views:
    """The training split of the dataset the run was trained on (``why``: what it is needed for,
    for the error when it is gone)."""
    data_dir = read_meta(Path(run_dir)).get("data_dir")
    if not data_dir or not Path(data_dir).is_dir():
        raise ExportError(f"{run_dir}: the dataset it was trained on ({data_dir}) is gone; {why}")
    return load_dataset(data_dir, cfg.data, splits=("train",)).splits["train"]


def rendered_training_views(
    model: torch.nn.Module,
    run_dir: Path,
    cfg,
    chunk: int,
    autocast: Callable | None,
    progress: Progress | None = None,
):
    """Yield a :class:`RenderedView` per training view of the run's dataset."""
    views = training_views(run_dir, cfg, "the training views are rendered from its cameras")
    for i in range(len(views.names)):
        out = render_view(model, views.poses[i], views.cams[i], chunk, autocast)
        yield RenderedView(
            views.images[i],
            views.poses[i],
            views.cams[i],
            out["opacity"].numpy(),
            out["depth"].numpy(),
        )
        if progress is not None:
            progress(1)


def points_of_view(v: RenderedView, min_opacity: float = OPACITY_FOR_DEPTH) -> PointCloud:
    """The expected-depth points of one rendered view where its opacity is at least
    ``min_opacity``."""
    rays = pixel_rays_opengl(v.pose, v.cam)
    keep = v.opacity >= min_opacity
    pts = rays.origins[keep] + v.ray_t[keep][:, None] * rays.directions[keep]
    return PointCloud(pts.astype(np.float64), np.clip(v.image[keep], 0.0, 1.0).astype(np.float64))


def colours_from_views(
    vertices: np.ndarray, views: list[RenderedView], tolerance: float
) -> np.ndarray:
    """``[n, 3]`` the mean training-image colour at each vertex's pixel over the views that see it
    (:func:`nerf.export.visibility.seen_in_view` with the rendered expected depth); grey where none
    does."""
    total = np.zeros((len(vertices), 3))
    count = np.zeros(len(vertices))
    for v in views:
        idx, pix = seen_in_view(vertices, v, tolerance)
        total[idx] += v.image.reshape(-1, 3)[pix]
        count[idx] += 1
    out = np.full((len(vertices), 3), 0.5)
    some = count > 0
    out[some] = total[some] / count[some, None]
    return out


# --------------------------------------------------------------------------------------------
# Only what the training cameras see


class Camera(NamedTuple):
    pose: np.ndarray  # [4, 4] OpenGL world_from_cam
    cam: object  # Pinhole


def depth_downscale(vertices: np.ndarray, camera: Camera, spacing: float) -> int:
    """The largest integer ``k`` with pixels of ``k`` x the camera's no wider than one grid cell at
    the nearest 1 % of ``vertices`` ``[n, 3]`` in front of it (1 at least): finer pixels tell no
    more about cell-sized faces."""
    _, z = project_opengl(vertices, camera.pose, camera.cam)
    z = z[z > 0]
    if len(z) == 0:
        return 1
    footprint = float(np.percentile(z, 1)) / camera.cam.fl_x
    return max(1, min(int(spacing / max(footprint, 1e-300)), camera.cam.w, camera.cam.h))


def grid_depth_views(
    grid: DensityGrid, cameras: list[Camera], vertices: np.ndarray, empty: float
) -> list[DepthView]:
    """The median depth through ``grid`` (:func:`nerf.export.visibility.depth_view`) of each camera,
    at :func:`depth_downscale`."""
    g = march_grid(grid.sigma, grid.lo, grid.spacing, empty)
    return [
        depth_view(g, c.pose, c.cam.downscaled(depth_downscale(vertices, c, grid.spacing)))
        for c in cameras
    ]


def visible_surface(
    mesh: SurfaceMesh, views: list[DepthView], tolerance: float, min_views: int
) -> tuple[SurfaceMesh, dict]:
    """The faces whose three vertices at least ``min_views`` of ``views`` see (within
    ``tolerance``, world units: :func:`nerf.export.visibility.seen_counts`), and what was
    dropped."""
    seen = seen_counts(mesh.vertices, views, tolerance) >= min_views  # [n]
    keep = seen[mesh.faces].all(1)  # [m]
    area = face_areas(mesh.vertices, mesh.faces)
    return submesh(mesh, keep), {
        "faces_dropped": int((~keep).sum()),
        "area_dropped": float(area[~keep].sum() / max(float(area.sum()), 1e-300)),
    }


# --------------------------------------------------------------------------------------------
# A trained run


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """What :func:`export_mesh` and :func:`export_points` compute."""

    resolution: int = 256  # grid samples along the longest side of the box
    level: float | None = None  # iso-level in world density (1 / world length); None: Eq. (1)
    # world (lo, hi); None: the run's box (for a contracted model: the box inside which space is
    # not contracted)
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    # faces kept: "seen", those whose three vertices at least min_views training views see, within
    # seen_tolerance grid cells of their median depth through the grid (visible_surface); "all":
    # every face, the inside of an object no camera sees too
    keep: KeepMode = "seen"
    seen_tolerance: float = 2.0  # grid cells
    min_views: int = 1
    # groups (connected components, those closer than group_gap grid cells merged) kept: None,
    # the largest that together hold keep_area of the area (keep_share); 0: all; n: the n with
    # most faces (keep_largest)
    largest: int | None = None
    keep_area: float = 0.99
    group_gap: float = 8.0
    # largest None: then the largest connected components that together hold speck_area of what
    # is left (the specks beyond them dropped)
    speck_area: float = 0.999
    # vertex colours: "normal", the field seen down the vertex normal over +-2 h
    # (colours_along_normals); "views", the training images that see the vertex within 2 h of the
    # rendered depth (colours_from_views); "none"
    colour: ColourMode = "normal"
    occupancy: bool = True  # hash-grid model: density times its occupancy grid
    chunk: int = 1 << 18  # points per forward pass
    max_points: int = 1_000_000  # point cloud: at most this many (a uniform random subset beyond)
    seed: int = 0  # the point cloud's subset
    # a grid estimated to need more than the safe share of the available memory
    # (pipeline.core.machine.check_memory): False refuses it, True warns and goes ahead
    allow_large: bool = False


def export_box(run: OpenRun, bounds=None) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` world: ``bounds`` or the run's box.

    Raises:
        ExportError: bounds that are not two finite corners ``lo < hi`` of 3 values each, or that
            reach further than :data:`MAX_BOUNDS_RATIO` times the run's box side from its centre.
    """
    box = run.model.box
    if bounds is None:
        return np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(np.r_[lo, hi])):
        raise ExportError(
            "bounds must be two corners of 3 finite numbers each, "
            f"got {lo.tolist()} and {hi.tolist()}"
        )
    if not np.all(hi > lo):
        raise ExportError(
            f"bounds must be two corners lo < hi on every axis, got {lo.tolist()} and {hi.tolist()}"
        )
    side = 2 * box.scale
    reach = float(np.abs(np.r_[lo, hi] - np.tile(box.centre.numpy(), 2)).max())
    if reach > MAX_BOUNDS_RATIO * side:
        raise ExportError(
            f"{run.run_dir}: bounds {lo.tolist()} to {hi.tolist()} reach {reach:.4g} from the "
            f"centre of the run's box (side {side:.4g}, centre {box.centre.tolist()}); at most "
            f"{MAX_BOUNDS_RATIO:g} box sides are allowed: give bounds around the scene"
        )
    return lo, hi


def check_grid_memory(lo: np.ndarray, hi: np.ndarray, cfg: ExportConfig) -> None:
    """Refuse (:class:`~pipeline.core.machine.ResourceError`) a grid over ``[lo, hi]`` at
    ``cfg.resolution`` estimated (:func:`grid_memory_bytes`) not to fit, before any is
    allocated; ``cfg.allow_large`` warns instead."""
    shape, _ = grid_shape(lo, hi, cfg.resolution)
    check_memory(
        grid_memory_bytes(shape, cfg.chunk),
        f"a density grid of {'x'.join(map(str, shape))} samples (resolution {cfg.resolution})",
        allow=cfg.allow_large,
    )


def check_export(run: OpenRun, cfg: ExportConfig) -> tuple[np.ndarray, np.ndarray]:
    """The world ``(lo, hi)`` of the grid ``cfg`` asks for, once its bounds
    (:func:`export_box`), resolution (:func:`grid_shape`) and memory (:func:`check_grid_memory`)
    are accepted: what :func:`density_grid` refuses, checked without sampling anything."""
    lo, hi = export_box(run, cfg.bounds)
    check_grid_memory(lo, hi, cfg)
    return lo, hi


def density_grid(
    run: OpenRun, cfg: ExportConfig = ExportConfig(), progress: Progress | None = None
) -> DensityGrid:
    """The run's density on the grid of ``cfg`` (:func:`sample_density` over :func:`export_box`),
    after :func:`check_grid_memory`: bounds and memory are refused before any sample is taken."""
    lo, hi = check_export(run, cfg)
    return sample_density(
        run.model.density_fn(cfg.occupancy),
        run.model.box,
        lo,
        hi,
        cfg.resolution,
        cfg.chunk,
        run.model.background.device,
        run.autocast,
        progress,
    )


def unseen_dropped(
    mesh: SurfaceMesh, grid: DensityGrid, cameras: list[Camera], level: float, cfg: ExportConfig
) -> tuple[SurfaceMesh, dict]:
    """:func:`visible_surface` with the median depth through ``grid`` of ``cameras``, and its
    record."""
    views = grid_depth_views(grid, cameras, mesh.vertices, EMPTY_FRACTION * level)
    seen, rec = visible_surface(mesh, views, cfg.seen_tolerance * grid.spacing, cfg.min_views)
    if len(seen.faces) == 0:
        raise ExportError(
            f"no face of the surface is seen by {cfg.min_views} of the {len(views)} training "
            f"views (within {cfg.seen_tolerance} cells of their median depth): nothing to export; "
            "keep every face (keep='all') to see what the density holds"
        )
    return seen, {
        **rec,
        "why": (
            f"a vertex of the face is not seen by {cfg.min_views} of the {len(views)} training "
            f"views: off the surface their median depth through the grid shows (tolerance "
            f"{cfg.seen_tolerance} cells), i.e. hidden inside or behind it, or transparent; "
            "area as a fraction of the marching-cubes surface"
        ),
        "depth_downscale": sorted({c.cam.w // v.cam.w for c, v in zip(cameras, views)}),
    }


def small_groups_dropped(
    mesh: SurfaceMesh, gap: float, cfg: ExportConfig
) -> tuple[SurfaceMesh, dict]:
    """:func:`keep_share` or :func:`keep_largest` by ``cfg.largest``, and its record (``gap``:
    world units)."""
    merged = f"connected components within {cfg.group_gap} grid cells of each other merged"
    if cfg.largest is None:
        kept, rec = keep_share(mesh, cfg.keep_area, gap)
        why = (
            f"groups ({merged}) beyond the largest that together hold {cfg.keep_area:.0%} of the "
            "area kept so far"
        )
        return kept, {**rec, "why": why}
    kept = keep_largest(mesh, cfg.largest, gap)
    why = f"all but the {cfg.largest} groups ({merged}) with most faces" if cfg.largest else ""
    return kept, {"faces_dropped": len(mesh.faces) - len(kept.faces), "why": why or "none"}


def surface_from_grid(
    grid: DensityGrid, cameras: list[Camera] | None, cfg: ExportConfig = ExportConfig()
) -> tuple[SurfaceMesh, dict]:
    """The surface of ``grid`` (module docstring; ``cameras``: the training cameras, unused with
    ``cfg.keep == "all"``) without colours, and what was dropped and why."""
    level = cfg.level if cfg.level is not None else auto_level(grid.spacing)
    mesh = extract_surface(grid, level)
    info = {"level": level, "marching_cubes_faces": len(mesh.faces)}
    if cfg.keep == "seen":
        mesh, info["unseen"] = unseen_dropped(mesh, grid, cameras, level, cfg)
    mesh, info["small_groups"] = small_groups_dropped(mesh, cfg.group_gap * grid.spacing, cfg)
    if cfg.largest is None:
        mesh, specks = keep_share(mesh, cfg.speck_area, 0.0)
        why = (
            "connected components beyond the largest that together hold "
            f"{cfg.speck_area:.1%} of the area kept so far"
        )
        info["specks"] = {**specks, "why": why}
    return mesh, info


def training_cameras(run: OpenRun) -> list[Camera]:
    """The cameras of the run's training views."""
    views = training_views(
        run.run_dir, run.cfg, "the faces its cameras see are kept (keep='all' keeps every face)"
    )
    return [Camera(p, c) for p, c in zip(views.poses, views.cams)]


def export_mesh(
    run: OpenRun,
    cfg: ExportConfig = ExportConfig(),
    progress: Progress | None = None,
    grid: DensityGrid | None = None,
) -> tuple[SurfaceMesh, dict]:
    """The run's surface (see module docstring) and what was done (``info``: level, spacing,
    what was dropped and why, counts, seconds)."""
    import time

    t0 = time.perf_counter()
    grid = grid if grid is not None else density_grid(run, cfg, progress)
    t_grid = time.perf_counter() - t0
    cameras = training_cameras(run) if cfg.keep == "seen" else None
    mesh, dropped = surface_from_grid(grid, cameras, cfg)
    t_mc = time.perf_counter() - t0 - t_grid
    if cfg.colour == "normal":
        cols = colours_along_normals(
            run.model,
            mesh.vertices,
            mesh.normals,
            2 * grid.spacing,
            cfg.chunk,
            autocast=run.autocast,
        )
        mesh = mesh._replace(colours=cols)
    elif cfg.colour == "views":
        views = list(
            rendered_training_views(
                run.model, run.run_dir, run.cfg, run.cfg.train.chunk_rays, run.autocast
            )
        )
        mesh = mesh._replace(colours=colours_from_views(mesh.vertices, views, 2 * grid.spacing))
    info = {
        "grid_shape": list(grid.sigma.shape),
        "spacing": grid.spacing,
        "level": dropped.pop("level"),
        "level_rule": "ln 2 / spacing" if cfg.level is None else "given",
        "box": [
            grid.lo.tolist(),
            (grid.lo + grid.spacing * (np.array(grid.sigma.shape) - 1)).tolist(),
        ],
        "n_vertices": len(mesh.vertices),
        "n_faces": len(mesh.faces),
        "dropped": dropped,
        "grid_s": t_grid,
        "surface_s": t_mc,
        "colour_s": time.perf_counter() - t0 - t_grid - t_mc,
        "colour": cfg.colour,
        "config": dataclasses.asdict(cfg),
    }
    return mesh, info


def export_points(
    run: OpenRun, cfg: ExportConfig = ExportConfig(), progress: Progress | None = None
) -> PointCloud:
    """The expected-depth point cloud of the training views (see module docstring)."""
    clouds = [
        points_of_view(v)
        for v in rendered_training_views(
            run.model, run.run_dir, run.cfg, run.cfg.train.chunk_rays, run.autocast, progress
        )
    ]
    pts = np.concatenate([c.points for c in clouds]) if clouds else np.zeros((0, 3))
    cols = np.concatenate([c.colours for c in clouds]) if clouds else np.zeros((0, 3))
    if len(pts) == 0:
        raise ExportError(
            f"{run.run_dir}: no training pixel is opaque "
            f"(rendered opacity >= {OPACITY_FOR_DEPTH}): no point to export"
        )
    if len(pts) > cfg.max_points:
        keep = np.sort(
            np.random.default_rng(cfg.seed).choice(len(pts), cfg.max_points, replace=False)
        )
        pts, cols = pts[keep], cols[keep]
    return PointCloud(pts, cols)
