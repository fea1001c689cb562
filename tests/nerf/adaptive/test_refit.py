"""The box refit (nerf.adaptive.refit): settling, cells seen empty,
the refitted box of a known sphere."""

from __future__ import annotations

import numpy as np

from nerf.adaptive import refit as R
from nerf.types import box_side
from pipeline.core.conventions import Pinhole, pixel_rays_opengl
from tests.nerf.data.test_bounds import fibonacci_cameras


def sphere_depth(
    pose: np.ndarray, cam: Pinhole, centre: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``(depth along unit rays, opacity)`` ``[h, w]`` of an opaque sphere
    (inf / 0 where missed)."""
    rays = pixel_rays_opengl(pose, cam)
    oc = rays.origins - centre
    b = np.sum(oc * rays.directions, -1)
    disc = b**2 - (np.sum(oc**2, -1) - r**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc >= 0) & (t > 0)
    return np.where(hit, t, np.inf), hit.astype(np.float32)


def test_settled_needs_enough_updates_and_a_small_change():
    assert not R.settled((0.5, 0.3, 0.2))  # too few updates
    assert not R.settled((0.9, 0.6, 0.5, 0.4, 0.3, 0.2))  # still shrinking by a third per update
    assert R.settled((0.9, 0.6, 0.5, 0.4, 0.3, 0.2, 0.195))
    assert not R.settled((1.0,) * 8)  # nothing found yet: a full grid is not settled
    assert R.settled(tuple(np.linspace(0.9, 0.1, 16)))  # never settles: decided after max_updates


def test_surface_depth_takes_the_nearest_neighbour_and_ignores_transparent_pixels():
    depth = np.full((5, 5), 4.0)
    depth[2, 2] = 1.0
    opacity = np.ones((5, 5))
    opacity[0, 0] = 0.0  # no surface: the ray leaves the box
    s = R.surface_depth(depth, opacity)
    assert s[1, 1] == 1.0 and s[3, 3] == 1.0 and s[0, 4] == 4.0  # 3x3 minimum around the near pixel
    assert s[0, 1] == 4.0  # a transparent neighbour does not pull the depth to inf
    only = R.surface_depth(np.full((3, 3), 2.0), np.zeros((3, 3)))
    assert np.isinf(only).all()


def test_a_cell_in_front_of_the_surface_is_seen_empty_one_behind_it_is_not():
    pose = np.eye(4)  # OpenGL camera at the origin looking down -z
    cam = Pinhole.from_fov_x(32, 32, 60.0)
    surface = np.full((32, 32), 5.0)
    cells = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, -7.0], [0.0, 0.0, 3.0], [100.0, 0.0, -2.0]])
    empty, seen = R.seen_empty(cells, 0.1, pose, cam, surface)
    assert empty.tolist() == [
        True,
        False,
        False,
        False,
    ]  # in front / behind / behind the camera / outside
    assert seen.tolist() == [True, True, False, False]


def test_refitted_box_of_a_sphere_holds_it_and_drops_free_space():
    centre, r = np.array([0.3, -0.2, 0.1]), 0.6
    lo, hi = (-2.0, -2.0, -2.0), (2.0, 2.0, 2.0)  # a loose box, 3.3x the sphere
    poses = fibonacci_cameras(30, 4.5, centre)
    cam = Pinhole.from_fov_x(48, 48, 50.0)
    res = 32
    centres, rho = R.grid_cell_centres(res, np.zeros(3), 2.0)
    half = 2.0 / res
    in_box = R.cells_in_box(centres, half, lo, hi)
    dist = np.linalg.norm(centres - centre, axis=1)
    views = [(p, cam, R.surface_depth(*sphere_depth(p, cam, centre, r))) for p in poses]
    sphere = dist < r + 2 * half  # the grid's occupied cells: the sphere, dilated
    # density an immature field leaves near a wall, and a blob in free space
    floaters = (centres[:, 0] > 1.8) | (np.linalg.norm(centres - [-1.4, 1.2, 1.0], axis=1) < 0.3)
    boxes = []
    for occupied in (sphere, sphere | floaters):
        kept = R.kept_cells(occupied, centres, rho, in_box, views)
        assert kept[dist < r].all()  # nothing of the object is cut
        assert not kept[floaters].any()
        boxes.append(R.refitted_box(kept, centres, half, lo, hi, padding=0.05))
    new = boxes[0]
    assert boxes[1] == new  # the floaters change nothing
    assert np.all(np.array(new[0]) <= centre - r) and np.all(np.array(new[1]) >= centre + r)
    # the surface tolerance keeps about a cell and a half of free space around it,
    # the margin one more
    assert box_side(*new) < 0.5 * box_side(lo, hi)


def test_refit_never_grows_and_skips_small_gains():
    res = 16
    centres, _ = R.grid_cell_centres(res, np.zeros(3), 1.0)
    half = 1.0 / res
    lo, hi = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
    small = np.all(np.abs(centres) < 0.25, axis=1)  # cells 6..9 of 16: [-0.25, 0.25]
    new_lo, new_hi = R.refitted_box(small, centres, half, lo, hi, padding=0.05)
    # one margin cell (0.125) and 5 % of the 0.5 extent per side
    np.testing.assert_allclose(new_lo, [-0.4] * 3)
    np.testing.assert_allclose(new_hi, [0.4] * 3)
    edge = np.all(np.abs(centres) < 0.25, axis=1) | (np.abs(centres - 0.97) < 0.1).all(1)
    grown_lo, grown_hi = R.refitted_box(
        edge, centres, 0.01 + half, lo, hi, padding=0.5, min_gain=1.01
    )
    assert all(n >= o for n, o in zip(grown_lo, lo)) and all(
        n <= o for n, o in zip(grown_hi, hi)
    )  # clipped
    almost_all = np.all(np.abs(centres) < 0.9, axis=1)
    assert (
        R.refitted_box(almost_all, centres, half, lo, hi, padding=0.05) is None
    )  # not worth a restart
    assert R.refitted_box(np.zeros(res**3, bool), centres, half, lo, hi, padding=0.05) is None
