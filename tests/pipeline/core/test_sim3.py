import numpy as np
import pytest

from pipeline.core.conventions import (
    Pinhole,
    opencv_from_opengl,
    opengl_from_opencv,
    pixel_rays_opengl,
    world_from_cam_opencv,
)
from pipeline.core.sim3 import (
    Sim3,
    pose_errors,
    ransac_sim3,
    refine_with_orientations,
    rotation_angle_deg,
    rotation_to_align,
    umeyama,
)
from tests.helpers import random_rotation


def axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def test_umeyama_recovers_exact_similarity():
    rng = np.random.default_rng(0)
    sim = Sim3(2.5, random_rotation(rng), rng.normal(size=3))
    src = rng.normal(size=(30, 3))
    est = umeyama(src, sim.apply(src))
    assert est.scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(est.rotation, sim.rotation, atol=1e-12)
    np.testing.assert_allclose(est.translation, sim.translation, atol=1e-12)


def test_ransac_sim3_with_noise_and_outliers():
    rng = np.random.default_rng(1)
    sim = Sim3(0.3, random_rotation(rng), rng.normal(size=3) * 5)
    src = rng.normal(size=(60, 3)) * 4
    dst = sim.apply(src) + rng.normal(size=(60, 3)) * 1e-3
    bad = rng.choice(60, 12, replace=False)
    dst[bad] += rng.normal(size=(12, 3)) * 3  # 20 % gross outliers
    est, inliers = ransac_sim3(src, dst, threshold=0.02)
    assert not inliers[bad].any() and inliers.sum() == 48
    assert est.scale == pytest.approx(0.3, rel=1e-3)
    assert rotation_angle_deg(est.rotation.T @ sim.rotation) < 0.05
    # Plain least squares is dragged by the outliers.
    ls = umeyama(src, dst)
    assert rotation_angle_deg(ls.rotation.T @ sim.rotation) > 0.5 or abs(ls.scale - 0.3) > 0.01


def test_sim3_inverse_and_pose_mapping():
    rng = np.random.default_rng(2)
    sim = Sim3(1.7, random_rotation(rng), rng.normal(size=3))
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(sim.inverse().apply(sim.apply(p)), p, atol=1e-12)
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = rng.normal(size=3)
    mapped = sim.apply_pose(pose[None])[0]
    np.testing.assert_allclose(mapped[:3, 3], sim.apply(pose[None, :3, 3])[0])
    np.testing.assert_allclose(mapped[:3, :3], sim.rotation @ pose[:3, :3])
    np.testing.assert_allclose(Sim3.from_dict(sim.to_dict()).matrix(), sim.matrix())


def test_pose_errors_zero_and_known_perturbation():
    rng = np.random.default_rng(3)
    poses = np.stack([np.eye(4)] * 4)
    for m in poses:
        m[:3, :3] = random_rotation(rng)
        m[:3, 3] = rng.normal(size=3)
    rot, dist = pose_errors(poses, poses)
    assert np.all(rot < 1e-5) and np.all(dist == 0)
    pert = poses.copy()
    pert[:, :3, :3] = axis_angle([1, 2, 3], 3.0) @ pert[:, :3, :3]
    pert[:, :3, 3] += np.array([0.3, 0.0, 0.4])
    rot, dist = pose_errors(pert, poses)
    np.testing.assert_allclose(rot, 3.0, atol=1e-9)
    np.testing.assert_allclose(dist, 0.5, atol=1e-12)


@pytest.mark.parametrize("deg", [0.0, 1e-4, 30.0, 179.9, 180.0])
def test_rotation_angle_is_robust(deg):
    assert rotation_angle_deg(axis_angle([0, 1, 1], deg)) == pytest.approx(deg, abs=1e-6)


def test_rotation_to_align():
    for a, b in [
        ([1, 0, 0], [0, 0, 1]),
        ([0, 0, 1], [0, 0, 1]),
        ([0, 0, 1], [0, 0, -1]),
        ([1, 2, 3], [-3, 1, 0.5]),
    ]:
        a, b = np.array(a, float), np.array(b, float)
        r = rotation_to_align(a, b)
        np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_colmap_pose_conversion_round_trip_and_rays_hit_the_same_points():
    """COLMAP's cam_from_world (OpenCV) -> OpenGL camera-to-world;
    pixel rays pass through the projected points."""
    rng = np.random.default_rng(4)
    r = random_rotation(rng)
    t = rng.normal(size=3)
    cam_from_world = np.concatenate([r, t[:, None]], 1)
    w_cv = world_from_cam_opencv(cam_from_world)
    np.testing.assert_allclose(np.linalg.inv(w_cv)[:3], cam_from_world, atol=1e-12)
    gl = opengl_from_opencv(w_cv)
    np.testing.assert_allclose(opencv_from_opengl(gl), w_cv, atol=1e-12)
    cam = Pinhole(50.0, 55.0, 32.0, 24.0, 64, 48)
    k = cam.matrix()
    # A point in front of the camera projected by COLMAP's model lands on pixel centre (i, j).
    i, j, depth = 10, 30, 3.0
    p_cam = depth * np.linalg.inv(k) @ np.array([i + 0.5, j + 0.5, 1.0])
    p_world = r.T @ (p_cam - t)
    rays = pixel_rays_opengl(gl, cam)
    o, d = rays.origins[j, i], rays.directions[j, i]
    off = p_world - o
    np.testing.assert_allclose(off - (off @ d) * d, 0.0, atol=1e-10)
    assert off @ d > 0


def test_orientations_fix_the_roll_that_collinear_centres_leave_free():
    rng = np.random.default_rng(5)
    n = 8
    true = np.stack([np.eye(4)] * n)
    true[:, :3, 3] = np.stack([np.linspace(-2, 2, n), np.zeros(n), np.zeros(n)], 1)  # a line
    for i in range(n):
        true[i, :3, :3] = random_rotation(rng)
    gauge = Sim3(0.5, random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    est = gauge.apply_pose(true)  # the same cameras in another frame
    # A fit of the centres alone cannot see a roll about the line: planted, it stays.
    roll = np.eye(3)
    c, s = np.cos(np.radians(3)), np.sin(np.radians(3))
    roll[1:, 1:] = [[c, -s], [s, c]]
    exact = gauge.inverse()
    loose = Sim3(exact.scale, roll @ exact.rotation, roll @ exact.translation)
    # the roll about the cameras' line moves no centre
    assert np.abs(loose.apply_pose(est)[:, :3, 3] - true[:, :3, 3]).max() < 1e-9
    rot, _ = pose_errors(loose.apply_pose(est), true)
    assert rot.min() == pytest.approx(3.0, abs=1e-3)
    fixed = refine_with_orientations(loose, est, true, arm=1.0)
    rot, dist = pose_errors(fixed.apply_pose(est), true)
    assert rot.max() < 1e-6 and dist.max() < 1e-6
    assert fixed.scale == pytest.approx(2.0)
