"""Mesh and point-cloud files: the one module of the shared core that imports trimesh.

A triangle mesh is ``(vertices [n, 3] float, faces [m, 3] int)``, counter-clockwise faces seen from
outside (their normals point out); colours are ``[n, 3]`` linear RGB in [0, 1], written as 8-bit
sRGB (what viewers show). The file format follows the extension: ``.ply``, ``.obj``, ``.glb`` (and
whatever else trimesh exports, e.g. ``.stl`` without colours; ``.gltf`` with its buffers embedded,
one file). Point clouds are written as PLY. Files are written through a temporary and a rename
(:func:`pipeline.core.fsutil.atomic_path`): a failed write leaves the old file, or none.

(synth reads its input meshes through trimesh in :mod:`synth.meshes`, its own copy: synth's
loader centres, scales and UV-maps what it reads, which this module must not do.)
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_path
from pipeline.core.imageio import srgb_from_linear

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


class MeshIOError(NerflabError, ValueError):
    pass


class Mesh(NamedTuple):
    vertices: np.ndarray  # [n, 3] float64, world
    faces: np.ndarray  # [m, 3] int64


def _rgba8(colours: np.ndarray | None, n: int) -> np.ndarray | None:
    if colours is None:
        return None
    c = np.asarray(colours, np.float64)
    if c.shape != (n, 3):
        raise MeshIOError(f"colours must be [{n}, 3] (one per vertex or point), got {c.shape}")
    rgb = np.round(np.clip(srgb_from_linear(np.clip(c, 0.0, 1.0)), 0.0, 1.0) * 255).astype(np.uint8)
    return np.concatenate([rgb, np.full((n, 1), 255, np.uint8)], 1)


def write_mesh(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    colours: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> Path:
    """Write a triangle mesh; the format follows the suffix (:data:`MESH_SUFFIXES`). Atomic (module
    docstring): an ``OSError`` (a full disk) leaves ``path`` as it was."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshIOError(
            f"{path}: unknown mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})"
        )
    v = np.asarray(vertices, np.float64)
    mesh = trimesh.Trimesh(
        v,
        np.asarray(faces, np.int64),
        vertex_normals=normals,
        vertex_colors=_rgba8(colours, len(v)),
        process=False,
    )
    suffix = path.suffix.lower()[1:]
    embed = {"embed_buffers": True} if suffix == "gltf" else {}  # no side files beside it
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type=suffix, **embed)
    return path


def write_points(path: str | Path, points: np.ndarray, colours: np.ndarray | None = None) -> Path:
    """Write a point cloud ``[n, 3]`` (with ``[n, 3]`` linear colours) as PLY (atomic, as
    :func:`write_mesh`)."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise MeshIOError(f"{path}: point clouds are written as .ply, got {path.suffix!r}")
    p = np.asarray(points, np.float64)
    cloud = trimesh.PointCloud(p, colors=_rgba8(colours, len(p)))
    with atomic_path(path) as tmp:
        cloud.export(str(tmp), file_type="ply")
    return path


def read_mesh(path: str | Path) -> Mesh:
    """The triangles of a mesh file (every geometry of a scene file, concatenated; unprocessed)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshIOError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(str(path), process=False, force="mesh")
    except Exception as e:  # trimesh raises many kinds for damaged files
        raise MeshIOError(f"{path}: cannot read as a mesh: {e}") from e
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), np.int64)
    if faces.ndim != 2 or len(faces) == 0:
        raise MeshIOError(f"{path}: holds no triangles")
    return Mesh(np.asarray(loaded.vertices, np.float64), faces)


def read_points(path: str | Path) -> np.ndarray:
    """``[n, 3]`` the vertices of a point-cloud (or mesh) file."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshIOError(f"{path}: point-cloud file not found")
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:
        raise MeshIOError(f"{path}: cannot read as a point cloud: {e}") from e
    return np.asarray(loaded.vertices, np.float64).reshape(-1, 3)
