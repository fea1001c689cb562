import math

import numpy as np
import pytest

from pipeline.core import conventions as cv
from tests.helpers import random_rotation, unproject_z_depth_opengl


def random_pose(rng):
    r = random_rotation(rng)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = rng.normal(size=3)
    return m


@pytest.mark.parametrize(
    "fwd,back",
    [
        (cv.mitsuba_from_opengl, cv.mitsuba_from_opengl),
        (cv.opencv_from_opengl, cv.opengl_from_opencv),
    ],
)
def test_round_trips(fwd, back):
    m = random_pose(np.random.default_rng(0))
    np.testing.assert_allclose(back(fwd(m)), m, atol=1e-12)
    np.testing.assert_allclose(fwd(m)[:3, 3], m[:3, 3])  # the camera centre never moves


def test_axes_meaning():
    # A camera at the origin looking down world -Y with +Z up.
    gl = cv.look_at_opengl([0, 0, 0], [0, -1, 0], up=[0, 0, 1])
    np.testing.assert_allclose(gl[:3, 2], [0, 1, 0], atol=1e-12)  # OpenGL looks along -Z
    np.testing.assert_allclose(gl[:3, 1], [0, 0, 1], atol=1e-12)  # +Y up
    np.testing.assert_allclose(
        gl[:3, 0], [-1, 0, 0], atol=1e-12
    )  # +X right: facing -Y, right is -X
    mi = cv.mitsuba_from_opengl(gl)
    np.testing.assert_allclose(mi[:3, 0], [1, 0, 0], atol=1e-12)  # Mitsuba +X is image left
    np.testing.assert_allclose(mi[:3, 2], [0, -1, 0], atol=1e-12)  # and it looks along +Z
    cvm = cv.opencv_from_opengl(gl)
    np.testing.assert_allclose(cvm[:3, 1], [0, 0, -1], atol=1e-12)  # OpenCV +Y is down
    np.testing.assert_allclose(cvm[:3, 2], [0, -1, 0], atol=1e-12)


def test_look_at_degenerate_up_gives_valid_frame():
    m = cv.look_at_opengl([0, 0, 5], [0, 0, 0], up=[0, 0, 1])  # looking straight down the up axis
    r = m[:3, :3]
    assert np.isfinite(r).all()
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="coincides"):
        cv.look_at_opengl([1, 1, 1], [1, 1, 1])


def test_bad_shape_error_says_what_it_got():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        cv.mitsuba_from_opengl(np.eye(3))


def test_project_unproject_round_trip():
    cam = cv.Pinhole.from_fov_x(40, 30, 50.0)
    pose = cv.look_at_opengl([3, -2, 1], [0, 0, 0])
    z = np.random.default_rng(2).uniform(1, 5, (cam.h, cam.w))
    pts = unproject_z_depth_opengl(z, pose, cam)
    uv, zz = cv.project_opengl(pts.reshape(-1, 3), pose, cam)
    i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5)
    np.testing.assert_allclose(uv[:, 0], i.ravel(), atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], j.ravel(), atol=1e-9)
    np.testing.assert_allclose(zz, z.ravel(), atol=1e-9)


def test_pixel_rays_pass_through_unprojected_points():
    cam = cv.Pinhole.from_fov_x(16, 12, 60.0)
    pose = cv.look_at_opengl([0, 4, 2], [0, 0, 0])
    rays = cv.pixel_rays_opengl(pose, cam)
    pts = unproject_z_depth_opengl(np.full((12, 16), 2.0), pose, cam)
    d = pts - rays.origins
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(d, rays.directions, atol=1e-12)


def test_pinhole_fov():
    cam = cv.Pinhole.from_fov_x(256, 256, 40.0)
    assert cam.fl_x == pytest.approx(128 / np.tan(np.radians(20)))
    assert np.degrees(cam.camera_angle_x) == pytest.approx(40.0)


# ---- camera helpers: one place for intrinsics, scaling, depth, the hold-out rule, the focus point


def test_intrinsics_from_fov_and_from_focal_agree():
    cam = cv.Pinhole.from_fov_x(200, 100, 40.0)
    by_angle = cv.intrinsics_from_json(
        {"camera_angle_x": cam.camera_angle_x}, None, 200, 100, "t.json"
    )
    by_focal = cv.intrinsics_from_json({"fl_x": cam.fl_x}, None, 200, 100, "t.json")
    np.testing.assert_allclose(by_angle[:6], cam[:6])
    np.testing.assert_allclose(by_focal[:6], cam[:6])


def test_per_frame_intrinsics_override_and_a_resized_image_rescales():
    meta = {"fl_x": 100.0, "fl_y": 90.0, "cx": 50.0, "cy": 40.0, "w": 100, "h": 80}
    cam = cv.intrinsics_from_json(
        meta, {"fl_x": 120.0}, 50, 40, "t.json"
    )  # the image is half the JSON's size
    assert cam == cv.Pinhole(60.0, 45.0, 25.0, 20.0, 50, 40)
    # camera_angle_x is resolution-free: the focal length follows the image, not the JSON's w
    cam = cv.intrinsics_from_json(
        {"camera_angle_x": 2 * math.atan(0.5), "w": 400, "h": 400}, None, 200, 200, "t"
    )
    assert cam.fl_x == pytest.approx(200.0) and cam.cx == pytest.approx(100.0)
    # w alone (no h) does not stretch one axis
    assert cv.intrinsics_from_json({"fl_x": 50.0, "w": 64}, None, 32, 32, "t") == cv.Pinhole(
        50.0, 50.0, 16.0, 16.0, 32, 32
    )


@pytest.mark.parametrize(
    "meta, match",
    [
        ({}, "no intrinsics"),
        ({"fl_x": 0.0}, "focal lengths must be positive"),
        ({"fl_x": -50.0}, "focal lengths must be positive"),
        ({"fl_x": float("nan")}, "not finite"),
        ({"fl_x": "wide"}, "must be numbers"),
        ({"camera_angle_x": 0.0}, "not a field of view"),
        ({"camera_angle_x": 4.0}, "not a field of view"),
        ({"fl_x": 10.0, "w": 0, "h": 10}, "image size must be positive"),
    ],
)
def test_impossible_intrinsics_are_refused_with_the_source(meta, match):
    with pytest.raises(cv.CameraError, match=match) as e:
        cv.intrinsics_from_json(meta, None, 32, 32, "data/transforms.json")
    assert str(e.value).startswith("data/transforms.json: ")


def test_downscaled_camera_projects_to_the_box_filtered_pixel():
    cam = cv.Pinhole(100.0, 110.0, 33.0, 29.0, 65, 61)
    small = cam.downscaled(4)
    assert (small.w, small.h) == (16, 15)
    pose = cv.look_at_opengl([0.3, -2.0, 0.5], [0.0, 0.0, 0.0])
    pts = np.array([[0.1, 0.2, -0.1], [-0.3, 0.0, 0.2]])
    uv, _ = cv.project_opengl(pts, pose, cam)
    uv_small, _ = cv.project_opengl(pts, pose, small)
    np.testing.assert_allclose(uv_small, uv / 4)  # pixel k*i..k*i+k-1 becomes pixel i


def test_z_from_ray_t_round_trips_through_unprojection():
    cam = cv.Pinhole(40.0, 45.0, 15.5, 12.0, 32, 24)
    pose = cv.look_at_opengl([1.0, -3.0, 0.7], [0.0, 0.0, 0.1])
    z = np.random.default_rng(0).uniform(1.0, 4.0, (24, 32))
    pts = unproject_z_depth_opengl(z, pose, cam)
    rays = cv.pixel_rays_opengl(pose, cam)
    ray_t = np.linalg.norm(pts - rays.origins, axis=-1)
    np.testing.assert_allclose(cv.z_from_ray_t(ray_t, cam), z, rtol=1e-12)
    np.testing.assert_allclose(rays.origins + ray_t[..., None] * rays.directions, pts, atol=1e-12)


def test_holdout_split_is_every_eighth():
    assert [cv.holdout_split(i, 7) for i in range(7)] == ["train"] * 7  # too few to hold any out
    splits = [cv.holdout_split(i, 17) for i in range(17)]
    assert [i for i, s in enumerate(splits) if s == "test"] == [0, 8, 16]
    assert [i for i, s in enumerate(splits) if s == "val"] == [1, 9]
    assert splits.count("train") == 12


def test_focus_point_of_cameras_looking_at_a_point():
    target = np.array([0.4, -0.2, 0.3])
    rng = np.random.default_rng(3)
    eyes = target + rng.normal(size=(9, 3)) * 3.0
    poses = np.stack([cv.look_at_opengl(e, target) for e in eyes])
    np.testing.assert_allclose(cv.focus_point(poses), target, atol=1e-9)
