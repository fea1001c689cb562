"""Geometry scores (pipeline.core.geometry_metrics): closed forms on planes,
spheres and known shifts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pipeline.core import geometry_metrics as gm
from pipeline.core.meshio import Mesh
from pipeline.core.sim3 import Sim3
from tests.helpers import random_rotation


def grid_patch(n: int = 20, side: float = 1.0, z: float = 0.0) -> Mesh:
    """A square ``side x side`` patch of the plane ``z``, ``n x n`` quads split in two,
    normals +Z."""
    u = np.linspace(0.0, side, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]
    a, b, c, d = i, i + (n + 1), i + (n + 2), i + 1
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return Mesh(v, faces)


def icosphere(radius: float = 1.0, subdiv: int = 3) -> Mesh:
    t = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    for _ in range(subdiv):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1)  # the new vertex of each face's edges ab, bc, ca
        v = np.concatenate([v, (v[uniq[:, 0]] + v[uniq[:, 1]]) / 2])
        a, b, c = f.T
        ab, bc, ca = mid
        f = np.concatenate(
            [np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))]
        )
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * radius
    return Mesh(v, f)


def test_closest_point_on_a_triangle_in_every_voronoi_region():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    cases = {  # query -> closest point (worked by hand)
        (0.2, 0.2, 0.5): (0.2, 0.2, 0.0),  # face
        (-1.0, -1.0, 0.0): (0.0, 0.0, 0.0),  # vertex a
        (2.0, -0.5, 0.0): (1.0, 0.0, 0.0),  # vertex b
        (-0.5, 2.0, 1.0): (0.0, 1.0, 0.0),  # vertex c
        (0.5, -1.0, 0.0): (0.5, 0.0, 0.0),  # edge ab
        (-1.0, 0.5, 0.0): (0.0, 0.5, 0.0),  # edge ac
        (1.0, 1.0, 0.0): (0.5, 0.5, 0.0),  # edge bc
    }
    p = np.array(list(cases))
    got = gm.closest_point_on_triangles(p, *(np.broadcast_to(x, p.shape) for x in (a, b, c)))
    np.testing.assert_allclose(got, np.array(list(cases.values())), atol=1e-12)


def test_anchors_cover_a_large_face():
    tri = np.array([[[0.0, 0, 0], [3, 0, 0], [0, 3, 0]]])
    anchors, owner = gm.face_anchors(tri, 0.5)
    assert (owner == 0).all() and len(anchors) == 5**2  # radius 2.24 -> 5-fold subdivision
    pts = gm.sample_surface(Mesh(tri[0], np.array([[0, 1, 2]])), 2000).points
    nearest = np.linalg.norm(pts[:, None] - anchors[None], axis=-1).min(1)
    assert nearest.max() <= 0.5


def test_distance_to_mesh_matches_brute_force_on_a_mixed_mesh():
    """Small and large faces together (a sphere on a ground of two big triangles),
    against testing every face."""
    sphere = icosphere(0.5, 2)
    ground = Mesh(
        np.array([[-6.0, -6, -0.6], [6, -6, -0.6], [6, 6, -0.6], [-6, 6, -0.6]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    mesh = gm.concatenate([sphere, ground])
    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 3)) * 0.8
    tri = mesh.vertices[mesh.faces]
    q = gm.closest_point_on_triangles(p[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    brute = np.linalg.norm(q - p[:, None], axis=-1).min(1)
    got = gm.distance_to_mesh(p, mesh).distance
    r = np.linalg.norm(tri - tri.mean(1, keepdims=True), axis=-1).max(1)
    assert (got >= brute - 1e-12).all() and (got - brute).max() <= 4 * np.median(
        r
    )  # the documented bound
    assert np.mean(np.abs(got - brute) < 1e-12) > 0.95  # and exact almost everywhere


def test_a_mesh_against_itself_scores_zero_and_full_fscore():
    m = icosphere(1.0, 3)
    s, acc, comp = gm.compare_surfaces(
        gm.sample_surface(m, 5000, 0), gm.sample_surface(m, 5000, 1), m, m, {"1pct": 0.02}
    )
    assert s["chamfer_l1"] == pytest.approx(0.0, abs=1e-12)
    assert acc.max() < 1e-12 and comp.max() < 1e-12
    assert s["fscore_1pct"] == 1.0 and s["normal_consistency"] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("shift", [1e-4, 0.01, 0.3])
def test_chamfer_of_a_plane_patch_shifted_along_its_normal_is_the_shift(shift):
    """Every point of the patch lies straight below a point of its copy at ``z = shift`` (the copy
    has the same outline), and nothing of the copy is nearer: both directed distances are exactly
    the shift."""
    a, b = grid_patch(10), grid_patch(10, z=shift)
    assert gm.chamfer_l1(a, b, n=5000) == pytest.approx(shift, rel=1e-9)
    _, acc, comp = gm.compare_surfaces(
        gm.sample_surface(a, 2000), gm.sample_surface(b, 2000, 1), a, b, {}
    )
    np.testing.assert_allclose(acc, shift, rtol=1e-9)
    np.testing.assert_allclose(comp, shift, rtol=1e-9)


def test_chamfer_of_concentric_spheres_is_the_radius_difference():
    """Two concentric spheres of radii 1 and 1.1 (finely tessellated):
    0.1 up to the flat facets' sag."""
    a, b = icosphere(1.0, 3), icosphere(1.1, 3)
    assert gm.chamfer_l1(a, b, n=5000) == pytest.approx(0.1, abs=3e-3)


def test_fscore_is_monotone_in_the_threshold():
    rng = np.random.default_rng(3)
    acc, comp = rng.exponential(0.02, 5000), rng.exponential(0.05, 4000)
    taus = np.linspace(0.0, 0.3, 61)
    scores = [gm.fscore(acc, comp, t) for t in taus]
    for (p0, r0, f0), (p1, r1, f1) in itertools.pairwise(scores):
        assert p1 >= p0 and r1 >= r0 and f1 >= f0
    assert scores[0] == (0.0, 0.0, 0.0) and scores[-1][2] > 0.99
    p, r, f = gm.fscore(np.array([0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), 0.5)  # P 1/2, R 3/4
    assert (p, r) == (0.5, 0.75) and f == pytest.approx(2 * 0.5 * 0.75 / 1.25)


def test_samples_are_uniform_by_area():
    """Two triangles of areas 1 and 3: a quarter of the samples on the first."""
    m = Mesh(
        np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]]),
        np.array([[0, 1, 2], [3, 4, 5]]),
    )
    s = gm.sample_surface(m, 40_000, 0)
    assert np.mean(s.points[:, 0] < 2.5) == pytest.approx(1 / 4, abs=0.01)
    np.testing.assert_allclose(np.abs(s.normals[:, 2]), 1.0)


def test_sim3_mapping_round_trips_and_scales_the_distances():
    rng = np.random.default_rng(1)
    sim = Sim3(0.37, random_rotation(rng), rng.normal(size=3))
    m = icosphere(1.0, 2)
    back = gm.transform(gm.transform(m, sim), sim.inverse())
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-12)
    a, b = grid_patch(), grid_patch(z=0.05)
    # distances measured in the mapped frame are the scale times those of the original frame
    assert gm.chamfer_l1(gm.transform(a, sim), gm.transform(b, sim), n=5000) == pytest.approx(
        0.37 * 0.05, rel=1e-9
    )
    n0, _ = gm.face_normals(m)
    n1, _ = gm.face_normals(gm.transform(m, sim))
    np.testing.assert_allclose(n1, n0 @ sim.rotation.T, atol=1e-9)  # orientation kept
