"""Triangle meshes: built-in procedural shapes with UVs, loading through trimesh, transforms, PLY.

This is the only module that imports trimesh. Meshes are plain arrays (:class:`TriMesh`) in world
units after :func:`transform_mesh`; the renderer receives them as binary PLY files with vertex
normals and ``u, v`` texture coordinates.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from synth.scene import MeshSpec, SceneError


class TriMesh(NamedTuple):
    vertices: np.ndarray  # [n_v, 3] float64
    faces: np.ndarray  # [n_f, 3] int64
    normals: np.ndarray  # [n_v, 3] float64, unit vertex normals
    uvs: np.ndarray | None  # [n_v, 2] float64 in [0, 1], or None


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, merge_tol: float = 1e-9) -> np.ndarray:
    """Area-weighted vertex normals; vertices at the same position (UV seams) share one normal."""
    v = vertices
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])  # |fn| = 2 area
    key = np.round(v / max(merge_tol, 1e-12)).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    acc = np.zeros((inverse.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, inverse[faces[:, k]], fn)
    n = acc[inverse]
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(norm > 0, n / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))


def _grid_faces(n_rows: int, n_cols: int) -> np.ndarray:
    """Two triangles per cell of an ``(n_rows+1) x (n_cols+1)`` vertex grid (counter-clockwise)."""
    r, c = np.meshgrid(np.arange(n_rows), np.arange(n_cols), indexing="ij")
    a = r * (n_cols + 1) + c
    b, d = a + 1, a + (n_cols + 1)
    e = d + 1
    return np.concatenate(
        [np.stack([a, d, e], -1).reshape(-1, 3), np.stack([a, e, b], -1).reshape(-1, 3)]
    )


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fn = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    return faces[np.linalg.norm(fn, axis=1) > 1e-14]


def _blob_radius(dirs: np.ndarray, seed: int) -> np.ndarray:
    """Smooth radius field r(d) = 1 + sum of a few low-frequency lobes (a potato-like shape)."""
    rng = np.random.default_rng(seed)
    r = np.ones(len(dirs))
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r += rng.uniform(0.06, 0.14) * np.cos(
            rng.integers(1, 4) * np.arccos(np.clip(dirs @ axis, -1, 1))
        )
    return r / r.max()


def uv_sphere(n_lat: int = 96, n_lon: int = 192, radius_fn=None) -> TriMesh:
    """Sphere of radius 1 (or ``radius_fn(dirs)``) with spherical UVs; the u-seam is duplicated."""
    theta = np.linspace(0.0, math.pi, n_lat + 1)  # from +Z (v = 0) to -Z (v = 1)
    phi = np.linspace(0.0, 2 * math.pi, n_lon + 1)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(
        -1, 3
    )
    r = radius_fn(dirs) if radius_fn is not None else np.ones(len(dirs))
    v = dirs * r[:, None]
    uv = np.stack([ph / (2 * math.pi), 1.0 - th / math.pi], -1).reshape(-1, 2)
    faces = _drop_degenerate(v, _grid_faces(n_lat, n_lon))  # grid order gives outward normals
    return TriMesh(v, faces, vertex_normals(v, faces), uv)


def torus(
    major: float = 0.75, minor: float = 0.3, n_major: int = 192, n_minor: int = 64
) -> TriMesh:
    """Torus around +Z with UVs (u along the major circle, v around the tube)."""
    a = np.linspace(0.0, 2 * math.pi, n_major + 1)
    b = np.linspace(0.0, 2 * math.pi, n_minor + 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    ring = major + minor * np.cos(B)
    v = np.stack([ring * np.cos(A), ring * np.sin(A), minor * np.sin(B)], -1).reshape(-1, 3)
    uv = np.stack([A / (2 * math.pi), B / (2 * math.pi)], -1).reshape(-1, 2)
    faces = _grid_faces(n_major, n_minor)
    faces = _orient_outward(
        v,
        faces,
        center_fn=lambda p: np.stack(
            [
                major * p[:, 0] / np.maximum(np.hypot(p[:, 0], p[:, 1]), 1e-12),
                major * p[:, 1] / np.maximum(np.hypot(p[:, 0], p[:, 1]), 1e-12),
                np.zeros(len(p)),
            ],
            -1,
        ),
    )
    return TriMesh(v, faces, vertex_normals(v, faces), uv)


def _orient_outward(v: np.ndarray, faces: np.ndarray, center_fn) -> np.ndarray:
    """Flip all faces if their normals point towards ``center_fn(face_centroid)``."""
    c = v[faces].mean(axis=1)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    if np.mean(np.sum(fn * (c - center_fn(c)), axis=1)) < 0:
        return faces[:, ::-1].copy()
    return faces


def box(subdiv: int = 8) -> TriMesh:
    """Cube [-1, 1]^3, each face a subdivided grid with its own UV square (sharp edges kept)."""
    verts, faces, uvs, offset = [], [], [], 0
    s = np.linspace(-1.0, 1.0, subdiv + 1)
    U, V = np.meshgrid(s, s, indexing="ij")
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((subdiv + 1, subdiv + 1, 3))
            a1, a2 = [k for k in range(3) if k != axis]
            p[..., axis] = sign
            p[..., a1] = U
            p[..., a2] = V
            p = p.reshape(-1, 3)
            f = _grid_faces(subdiv, subdiv)
            normal = np.zeros(3)
            normal[axis] = sign
            fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
            if np.mean(fn @ normal) < 0:
                f = f[:, ::-1]
            face_id = axis * 2 + (sign > 0)
            uv = np.stack(
                [
                    (U.ravel() + 1) / 2 / 3 + (face_id % 3) / 3,
                    (V.ravel() + 1) / 2 / 2 + (face_id // 3) / 2,
                ],
                -1,
            )
            verts.append(p)
            faces.append(f + offset)
            uvs.append(uv)
            offset += len(p)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    n = np.zeros_like(v)  # flat per-side normals: each side has its own vertices
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return TriMesh(v, f, n, np.concatenate(uvs))


def plane(subdiv: int = 4) -> TriMesh:
    """Square [-1, 1]^2 in the z = 0 plane facing +Z."""
    s = np.linspace(-1.0, 1.0, subdiv + 1)
    U, V = np.meshgrid(s, s, indexing="ij")
    v = np.stack([U, V, np.zeros_like(U)], -1).reshape(-1, 3)
    f = _grid_faces(subdiv, subdiv)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if np.mean(fn[:, 2]) < 0:
        f = f[:, ::-1].copy()
    uv = np.stack([(U.ravel() + 1) / 2, (V.ravel() + 1) / 2], -1)
    return TriMesh(v, f, np.tile([0.0, 0.0, 1.0], (len(v), 1)), uv)


def builtin_shape(shape: str, seed: int = 0) -> TriMesh:
    if shape == "sphere":
        return uv_sphere()
    if shape == "blob":
        return uv_sphere(radius_fn=lambda d: _blob_radius(d, seed))
    if shape == "torus":
        return torus()
    if shape == "box":
        return box()
    if shape == "plane":
        return plane()
    raise SceneError(f"unknown built-in shape {shape!r}")


def load_mesh_file(path: Path) -> TriMesh:
    """Load any mesh trimesh reads; a multi-mesh file (GLB/GLTF scene) is concatenated."""
    import trimesh

    if not path.is_file():
        raise SceneError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        raise SceneError(f"{path}: cannot read mesh: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh):
        raise SceneError(f"{path}: file holds no triangle mesh")
    v = np.asarray(loaded.vertices, np.float64)
    f = np.asarray(loaded.faces, np.int64)
    if len(v) == 0 or len(f) == 0:
        raise SceneError(f"{path}: mesh is empty (no vertices or faces)")
    if not np.isfinite(v).all():
        raise SceneError(f"{path}: mesh has non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise SceneError(f"{path}: mesh faces index vertices out of range")
    uv = None
    visual_uv = getattr(getattr(loaded, "visual", None), "uv", None)
    if visual_uv is not None and len(visual_uv) == len(v):
        uv = np.asarray(visual_uv, np.float64)
    return TriMesh(v, f, vertex_normals(v, f), uv)


def euler_xyz_matrix(rotate_deg) -> np.ndarray:
    """Rotation ``R = Rz @ Ry @ Rx`` (X applied first), angles in degrees."""
    x, y, z = np.radians(rotate_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]])
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    rz = np.array([[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]])
    return rz @ ry @ rx


def world_from_object(spec: MeshSpec) -> np.ndarray:
    """``[4, 4]`` object-to-world transform: scale, then rotate, then translate."""
    s = np.broadcast_to(np.asarray(spec.scale, np.float64), (3,))
    m = np.eye(4)
    m[:3, :3] = euler_xyz_matrix(spec.rotate_deg) @ np.diag(s)
    m[:3, 3] = spec.translate
    return m


def transform_mesh(mesh: TriMesh, world_from_obj: np.ndarray) -> TriMesh:
    a = world_from_obj[:3, :3]
    v = mesh.vertices @ a.T + world_from_obj[:3, 3]
    n = mesh.normals @ np.linalg.inv(a)  # normals transform with the inverse transpose
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    faces = mesh.faces if np.linalg.det(a) > 0 else mesh.faces[:, ::-1].copy()
    return TriMesh(v, faces, n, mesh.uvs)


def mesh_for_spec(spec: MeshSpec, resolve) -> TriMesh:
    """World-space mesh for a :class:`MeshSpec`; ``resolve`` maps a relative path to a Path."""
    base = (
        builtin_shape(spec.shape, spec.shape_seed)
        if spec.shape
        else load_mesh_file(resolve(spec.file))
    )
    s = np.asarray(spec.scale, np.float64)
    if not np.isfinite(s).all() or np.any(s == 0):
        raise SceneError(
            f"mesh {spec.name or spec.file or spec.shape!r}: scale must be finite and non-zero, "
            f"got {spec.scale}"
        )
    return transform_mesh(base, world_from_object(spec))


def write_ply(path: Path, mesh: TriMesh) -> None:
    """Binary little-endian PLY with x y z nx ny nz [u v] per vertex.

    Mitsuba's ``ply`` plugin reads the u, v columns.
    """
    n_v = len(mesh.vertices)
    cols = [mesh.vertices, mesh.normals] + ([mesh.uvs] if mesh.uvs is not None else [])
    vert = np.concatenate(cols, axis=1).astype("<f4")
    props = ["x", "y", "z", "nx", "ny", "nz"] + (["u", "v"] if mesh.uvs is not None else [])
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n_v}"]
    header += [f"property float {p}" for p in props]
    header += [
        f"element face {len(mesh.faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = mesh.faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(vert.tobytes())
        f.write(face.tobytes())


def aabb(meshes: list[TriMesh]) -> tuple[np.ndarray, np.ndarray]:
    v = np.concatenate([m.vertices for m in meshes])
    return v.min(axis=0), v.max(axis=0)


def point_inside(mesh: TriMesh, points: np.ndarray) -> np.ndarray:
    """Which points lie inside a closed mesh (|generalised winding number| > 0.5).

    The winding number (sum of signed solid angles of the triangles, / 4 pi) is robust and needs no
    spatial index; for open meshes it degrades gracefully (values between 0 and 1).
    """
    p = np.asarray(points, np.float64)
    tri = mesh.vertices[mesh.faces]  # [n_f, 3, 3]
    out = np.zeros(len(p), bool)
    for k, q in enumerate(p):
        a, b, c = (tri[:, i] - q for i in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        w = np.sum(2.0 * np.arctan2(num, den)) / (4 * math.pi)
        out[k] = abs(w) > 0.5  # either face orientation
    return out
