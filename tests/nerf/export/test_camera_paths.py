"""Camera paths against closed forms: where the cameras sit, what they look at, which way is up."""

from __future__ import annotations

import numpy as np
import pytest

from nerf.export.camera_paths import camera_ring, mean_up, orbit_poses, path_poses, spiral_poses
from pipeline.core.conventions import look_at_opengl


def ring_of_cameras(
    up=(0.0, 0.0, 1.0), centre=(0.5, -0.2, 0.1), n: int = 12, seed: int = 0
) -> np.ndarray:
    """``[n, 4, 4]`` cameras on a hemisphere about ``centre`` (elevations 10-60 degrees about
    ``up``, distances 2.5-3.5) looking at it."""
    rng = np.random.default_rng(seed)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    a0 = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    a0 /= np.linalg.norm(a0)
    a1 = np.cross(up, a0)
    out = []
    for k in range(n):
        az = 2 * np.pi * k / n + rng.uniform(-0.1, 0.1)
        el = np.radians(rng.uniform(10, 60))
        d = rng.uniform(2.5, 3.5)
        eye = np.asarray(centre) + d * (
            np.cos(el) * (np.cos(az) * a0 + np.sin(az) * a1) + np.sin(el) * up
        )
        out.append(look_at_opengl(eye, centre, up))
    return np.stack(out)


UPS = [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.3, -0.4, 0.8)]


def looks_at(poses: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``[n]`` the cosine between each camera's viewing direction (-Z)
    and the direction to ``target``."""
    to = target - poses[:, :3, 3]
    to /= np.linalg.norm(to, axis=1, keepdims=True)
    return np.einsum("ni,ni->n", -poses[:, :3, 2], to)


@pytest.mark.parametrize("up", UPS)
def test_mean_up_of_cameras_on_a_ring_is_the_ring_axis(up):
    poses = ring_of_cameras(up, n=24)
    u = np.asarray(up) / np.linalg.norm(up)
    # every camera's +Y has a positive component along u, horizontal parts cancel around the ring
    assert np.degrees(np.arccos(np.clip(mean_up(poses) @ u, -1, 1))) < 5.0


@pytest.mark.parametrize("up", UPS)
def test_orbit_cameras_look_at_the_centre_at_constant_distance_and_height(up):
    centre = np.array([0.5, -0.2, 0.1])
    train = ring_of_cameras(up, centre)
    orbit = orbit_poses(train, centre, 30)
    u = mean_up(train)
    rel_train = train[:, :3, 3] - centre
    rel = orbit[:, :3, 3] - centre
    assert orbit.shape == (30, 4, 4)
    np.testing.assert_allclose(looks_at(orbit, centre), 1.0, atol=1e-12)
    # distance d = mean(d_i), height h = mean(h_i): the radius about the axis is constant,
    # sqrt(d^2 - h^2)
    d, h = np.linalg.norm(rel_train, axis=1).mean(), (rel_train @ u).mean()
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), d, rtol=1e-12)
    np.testing.assert_allclose(rel @ u, h, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(rel - np.outer(rel @ u, u), axis=1), np.sqrt(d * d - h * h), rtol=1e-12
    )
    # rotations are proper (orthonormal, det +1)
    r = orbit[:, :3, :3]
    np.testing.assert_allclose(
        r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


@pytest.mark.parametrize("up", UPS)
def test_orbit_up_is_that_of_the_training_cameras_without_roll(up):
    train = ring_of_cameras(up)
    u = mean_up(train)
    orbit = orbit_poses(train, np.array([0.5, -0.2, 0.1]), 36)
    np.testing.assert_allclose(
        orbit[:, :3, 0] @ u, 0.0, atol=1e-12
    )  # camera +X horizontal: no roll
    assert (orbit[:, :3, 1] @ u > 0).all()  # camera +Y on the side of the training cameras' up
    mean = orbit[:, :3, 1].mean(0)
    np.testing.assert_allclose(
        mean / np.linalg.norm(mean), u, atol=1e-12
    )  # a full circle: the mean up is u


def test_orbit_is_a_closed_loop_of_equal_steps_starting_at_the_first_camera():
    centre = np.array([0.5, -0.2, 0.1])
    train = ring_of_cameras(centre=centre)
    n = 40
    orbit = orbit_poses(train, centre, n)
    c = orbit[:, :3, 3]
    steps = np.linalg.norm(
        np.diff(np.concatenate([c, c[:1]]), axis=0), axis=1
    )  # ... last -> first included
    radius = np.linalg.norm(
        (c - centre) - np.outer((c - centre) @ mean_up(train), mean_up(train)), axis=1
    )[0]
    np.testing.assert_allclose(
        steps, 2 * radius * np.sin(np.pi / n), rtol=1e-9
    )  # chord of 2 pi / n
    # frame 0 at the first training camera's azimuth
    ring = camera_ring(train, centre)
    assert (c[0] - centre) @ ring.axis1 == pytest.approx(0.0, abs=1e-12)
    assert (c[0] - centre) @ ring.axis0 > 0


def test_spiral_sweeps_the_training_elevations_and_closes():
    centre = np.array([0.5, -0.2, 0.1])
    train = ring_of_cameras(centre=centre, n=16)
    n = 48
    spiral = spiral_poses(train, centre, n)
    ring = camera_ring(train, centre)
    e_lo, e_hi = np.percentile(ring.elevations, [10, 90])
    rel = spiral[:, :3, 3] - centre
    dist = np.linalg.norm(rel, axis=1)
    elev = np.arcsin(rel @ ring.up / dist)
    np.testing.assert_allclose(dist, ring.distances.mean(), rtol=1e-12)
    np.testing.assert_allclose(looks_at(spiral, centre), 1.0, atol=1e-12)
    theta = 2 * np.pi * np.arange(n) / n
    np.testing.assert_allclose(elev, e_lo + (e_hi - e_lo) * (1 - np.cos(theta)) / 2, atol=1e-9)
    assert elev.min() == pytest.approx(e_lo) and elev[n // 2] == pytest.approx(e_hi)
    # the loop closes: last -> first is a step like the others
    step = np.linalg.norm(np.diff(np.concatenate([rel, rel[:1]]), axis=0), axis=1)
    assert step[-1] <= 1.5 * np.median(step)


def test_path_poses_names_the_paths_and_refuses_others():
    train = ring_of_cameras()
    np.testing.assert_array_equal(
        path_poses("orbit", train, np.zeros(3), 5), orbit_poses(train, np.zeros(3), 5)
    )
    with pytest.raises(ValueError, match="unknown camera path 'zoom'"):
        path_poses("zoom", train, np.zeros(3), 5)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((0, 4, 4)), "shape"),
        (np.zeros((3, 3, 4)), "shape"),
    ],
)
def test_bad_poses_are_refused_naming_the_shape(bad, match):
    with pytest.raises(ValueError, match=match):
        orbit_poses(bad, np.zeros(3), 4)


def test_cameras_all_above_the_centre_still_give_an_orbit():
    """Every training camera on the up axis (looking sideways, so no horizontal offset): azimuth 0
    falls back to a perpendicular and the orbit looks straight down."""
    train = np.stack([look_at_opengl((0, 0, z), (1, 0, z), up=(0, 0, 1)) for z in (2.0, 3.0)])
    orbit = orbit_poses(train, np.zeros(3), 8)
    assert np.isfinite(orbit).all()
    np.testing.assert_allclose(looks_at(orbit, np.zeros(3)), 1.0, atol=1e-12)
