"""A reconstructed surface against the true one: accuracy, completeness, Chamfer-L1, F, normals.

Notation. ``P`` is the prediction, ``T`` the truth: triangle meshes in one frame (world units).
Points are drawn uniformly by area, ``p_i ~ P`` and ``t_j ~ T`` (:func:`sample_surface`);
``d(x, M)`` is the exact Euclidean distance from ``x`` to the nearest *triangle* of ``M``
(:func:`distance_to_mesh`), not to the nearest sample of it, so a surface compared with itself
scores 0 whatever the sample count::

    accuracy       a_i = d(p_i, T)      how far what was built lies from the truth
    completeness   c_j = d(t_j, P)      how far the truth lies from what was built
    Chamfer-L1     (mean a + mean c) / 2
    precision(tau) = #{a_i < tau} / n_P,    recall(tau) = #{c_j < tau} / n_T
    F(tau)         = 2 precision recall / (precision + recall)     (0 when both are 0)
    normals        mean over both sample sets of |n(x) . n(nearest point)|, face normals

(F-score as in Tanks and Temples, Knapitsch et al. 2017; normal consistency as in Occupancy
Networks, Mescheder et al. 2019, the absolute value because a mesh's orientation is a convention.)
``F`` is non-decreasing in ``tau`` (both counts are). Accuracy and completeness are reported as the
mean and the 90th percentile.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pipeline.core.meshio import Mesh
from pipeline.core.sim3 import Sim3

QUERY_CHUNK = 1 << 15  # points per batch of exact point-triangle tests


class SurfaceSamples(NamedTuple):
    points: np.ndarray  # [n, 3]
    normals: np.ndarray  # [n, 3] unit normal of the face each point lies on


class Nearest(NamedTuple):
    distance: np.ndarray  # [n] exact distance to the nearest triangle
    normal: np.ndarray  # [n, 3] that triangle's unit normal
    face: np.ndarray  # [n] its index


def face_normals(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """``([m, 3] unit normals, [m] areas)`` of the faces (zero normals for degenerate faces)."""
    tri = mesh.vertices[mesh.faces]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cr, axis=1)
    return cr / np.maximum(norm, 1e-300)[:, None], 0.5 * norm


def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> SurfaceSamples:
    """``n`` points uniform over the surface's area (face ~ area, then ``sqrt`` barycentric
    sampling)."""
    normals, area = face_normals(mesh)
    total = float(area.sum())
    if not total > 0:
        raise ValueError(f"the mesh has no area to sample ({len(mesh.faces)} faces)")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    tri = mesh.vertices[mesh.faces[face]]
    pts = (
        tri[:, 0] * (1 - s)[:, None]
        + tri[:, 1] * (s * (1 - r2))[:, None]
        + tri[:, 2] * (s * r2)[:, None]
    )
    return SurfaceSamples(pts, normals[face])


def _safe_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a / b`` with 0 where ``b`` is 0 (degenerate triangles: the branch is then not the one
    taken)."""
    return np.divide(a, b, out=np.zeros_like(a), where=b != 0)


def closest_point_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """``[..., 3]`` the point of triangle ``(a, b, c)`` nearest to ``p`` (all ``[..., 3]``).

    Ericson, Real-Time Collision Detection (2005), Sec. 5.1.5: the Voronoi region of ``p`` (a
    vertex, an edge or the face) decides the closest point; the branches below are his, evaluated
    for every element and selected with masks (the first matching region of his order wins).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    v, w = _safe_div(vb, denom), _safe_div(vc, denom)
    out = a + ab * v[..., None] + ac * w[..., None]  # inside the face
    e = (d4 - d3) + (d5 - d6)
    sel = [  # Ericson's order, last assignment first so that the earlier regions win
        (
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
            b + (c - b) * _safe_div(d4 - d3, e)[..., None],
        ),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * _safe_div(d2, d2 - d6)[..., None]),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * _safe_div(d1, d1 - d3)[..., None]),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, value in sel:
        out = np.where(mask[..., None], value, out)
    return out


def face_anchors(tri: np.ndarray, r_target: float) -> tuple[np.ndarray, np.ndarray]:
    """``([q, 3] anchors, [q] their face)``: points on the faces such that every point of a face
    lies within about ``r_target`` of one of its anchors -- the centroid of a face no larger than
    that, else the centroids of the ``s^2`` triangles of its ``s``-fold subdivision
    (``s = ceil(r / r_target)``)."""
    centroid = tri.mean(1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=-1).max(1)
    s = np.maximum(1, np.ceil(radius / r_target)).astype(np.int64)
    pts, owner = [centroid[s == 1]], [np.flatnonzero(s == 1)]
    for k in np.unique(s[s > 1]):
        faces = np.flatnonzero(s == k)
        i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
        up = (
            i + j <= k - 1
        )  # sub-triangles pointing like the face, and the flipped ones between them
        down = i + j <= k - 2
        bary = (
            np.concatenate(
                [
                    np.stack([i[up] + 1 / 3, j[up] + 1 / 3], 1),
                    np.stack([i[down] + 2 / 3, j[down] + 2 / 3], 1),
                ]
            )
            / k
        )
        t = tri[faces]  # [f, 3, 3]
        p = (
            t[:, None, 0]
            + bary[None, :, :1] * (t[:, None, 1] - t[:, None, 0])
            + bary[None, :, 1:] * (t[:, None, 2] - t[:, None, 0])
        )
        pts.append(p.reshape(-1, 3))
        owner.append(np.repeat(faces, len(bary)))
    return np.concatenate(pts), np.concatenate(owner)


def distance_to_mesh(points: np.ndarray, mesh: Mesh, k: int = 8) -> Nearest:
    """The distance from each of ``points`` ``[n, 3]`` to the nearest triangle of ``mesh``.

    Candidates: the faces of the ``k`` nearest *anchors* (:func:`face_anchors`, in a k-d tree),
    tested exactly; an anchor is a face's centroid, or, for a face larger than ``r_a`` = four times
    the median face (a ground plane of two triangles, say), the centroids of its subdivision. Bound:
    the nearest point ``q`` of the mesh lies within ``r_a`` of an anchor of its face, so the nearest
    anchor is at most ``d + r_a`` away (``d = |p - q|``) and its face at most that: the result
    exceeds the exact distance by at most ``r_a`` (about an edge), and is exact whenever the
    ``k``-th anchor lies farther than ``result + r_a`` -- in practice for nearly every point within
    a few edges of the mesh. (An exact search for far points would need ever more candidates: a
    floater 100 edges away, thousands.)
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    normals, _ = face_normals(mesh)
    tri = mesh.vertices[mesh.faces]  # [m, 3, 3]
    radius = np.linalg.norm(tri - tri.mean(1)[:, None], axis=-1).max(1)
    anchors, owner = face_anchors(tri, 4.0 * max(float(np.median(radius)), 1e-12))
    tree = cKDTree(anchors)
    kk = min(k, len(anchors))
    best = np.full(len(points), np.inf)
    face = np.zeros(len(points), np.int64)
    step = max(1, QUERY_CHUNK // kk)
    for i0 in range(0, len(points), step):
        idx = np.arange(i0, min(len(points), i0 + step))
        _, ii = tree.query(points[idx], kk, workers=-1)
        cand = owner[ii.reshape(len(idx), -1)]  # [q, k] face indices
        t = tri[cand]  # [q, k, 3, 3]
        q = closest_point_on_triangles(points[idx, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        d = np.linalg.norm(q - points[idx, None], axis=-1)
        j = d.argmin(1)
        best[idx] = d[np.arange(len(idx)), j]
        face[idx] = cand[np.arange(len(idx)), j]
    return Nearest(best, normals[face], face)


def distance_stats(d: np.ndarray) -> dict:
    """``{"mean", "p90"}`` of distances (None for an empty set)."""
    if len(d) == 0:
        return {"mean": None, "p90": None}
    return {"mean": float(np.mean(d)), "p90": float(np.percentile(d, 90))}


def fscore(
    accuracy: np.ndarray, completeness: np.ndarray, tau: float
) -> tuple[float, float, float]:
    """``(precision, recall, F)`` at distance ``tau`` (see the module docstring)."""
    p = float(np.mean(accuracy < tau)) if len(accuracy) else 0.0
    r = float(np.mean(completeness < tau)) if len(completeness) else 0.0
    return p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)


def compare_surfaces(
    pred: SurfaceSamples,
    truth: SurfaceSamples,
    pred_mesh: Mesh,
    truth_mesh: Mesh,
    thresholds: dict[str, float],
) -> tuple[dict, np.ndarray, np.ndarray]:
    """The scores of the module docstring from samples of each surface and the meshes they are
    measured against; ``thresholds`` names each ``tau`` (``{"1pct": 0.02}`` gives ``fscore_1pct``,
    ``precision_1pct``, ``recall_1pct``).

    Returns ``(scores, accuracy [n_P], completeness [n_T])``.
    """
    acc = distance_to_mesh(pred.points, truth_mesh)
    comp = distance_to_mesh(truth.points, pred_mesh)
    a, c = distance_stats(acc.distance), distance_stats(comp.distance)
    out = {
        "accuracy_mean": a["mean"],
        "accuracy_p90": a["p90"],
        "completeness_mean": c["mean"],
        "completeness_p90": c["p90"],
        "chamfer_l1": None
        if a["mean"] is None or c["mean"] is None
        else 0.5 * (a["mean"] + c["mean"]),
    }
    for name, tau in thresholds.items():
        p, r, f = fscore(acc.distance, comp.distance, tau)
        out.update({f"precision_{name}": p, f"recall_{name}": r, f"fscore_{name}": f})
    dots = np.concatenate(
        [np.abs((pred.normals * acc.normal).sum(-1)), np.abs((truth.normals * comp.normal).sum(-1))]
    )
    out["normal_consistency"] = float(dots.mean()) if len(dots) else None
    return out, acc.distance, comp.distance


def chamfer_l1(a: Mesh, b: Mesh, n: int = 100_000, seed: int = 0) -> float:
    """Chamfer-L1 of two meshes (``n`` samples of each; see the module docstring)."""
    scores, _, _ = compare_surfaces(
        sample_surface(a, n, seed), sample_surface(b, n, seed + 1), a, b, {}
    )
    return scores["chamfer_l1"]


def concatenate(meshes: list[Mesh]) -> Mesh:
    """One mesh holding the triangles of all of ``meshes``."""
    if not meshes:
        raise ValueError("no meshes to concatenate")
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
    )


def transform(mesh: Mesh, sim: Sim3) -> Mesh:
    """``mesh`` with its vertices mapped by ``sim`` (a similarity keeps the faces' orientation)."""
    return Mesh(sim.apply(mesh.vertices), mesh.faces)


def diagonal(points: np.ndarray) -> float:
    """The length of the diagonal of the axis-aligned box of ``points`` ``[n, 3]``."""
    return float(np.linalg.norm(np.max(points, 0) - np.min(points, 0)))
