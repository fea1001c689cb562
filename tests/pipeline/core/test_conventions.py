import numpy as np
import pytest

from pipeline.core import conventions as cv


def random_pose(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = rng.normal(size=3)
    return m


@pytest.mark.parametrize("fwd,back", [
    (cv.opengl_from_mitsuba, cv.mitsuba_from_opengl),
    (cv.opencv_from_opengl, cv.opengl_from_opencv),
    (cv.opencv_from_mitsuba, cv.mitsuba_from_opencv),
])
def test_round_trips(fwd, back):
    m = random_pose(np.random.default_rng(0))
    np.testing.assert_allclose(back(fwd(m)), m, atol=1e-12)
    np.testing.assert_allclose(fwd(m)[:3, 3], m[:3, 3])  # the camera centre never moves


def test_chain_is_consistent():
    m = random_pose(np.random.default_rng(1))
    np.testing.assert_allclose(cv.opencv_from_opengl(cv.opengl_from_mitsuba(m)), cv.opencv_from_mitsuba(m), atol=1e-12)


def test_axes_meaning():
    # A camera at the origin looking down world -Y with +Z up.
    gl = cv.look_at_opengl([0, 0, 0], [0, -1, 0], up=[0, 0, 1])
    np.testing.assert_allclose(gl[:3, 2], [0, 1, 0], atol=1e-12)  # OpenGL looks along -Z
    np.testing.assert_allclose(gl[:3, 1], [0, 0, 1], atol=1e-12)  # +Y up
    np.testing.assert_allclose(gl[:3, 0], [-1, 0, 0], atol=1e-12)  # +X right: facing -Y, right is -X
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
        cv.opengl_from_mitsuba(np.eye(3))


def test_project_unproject_round_trip():
    cam = cv.Pinhole.from_fov_x(40, 30, 50.0)
    pose = cv.look_at_opengl([3, -2, 1], [0, 0, 0])
    z = np.random.default_rng(2).uniform(1, 5, (cam.h, cam.w))
    pts = cv.unproject_z_depth_opengl(z, pose, cam)
    uv, zz = cv.project_opengl(pts.reshape(-1, 3), pose, cam)
    i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5)
    np.testing.assert_allclose(uv[:, 0], i.ravel(), atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], j.ravel(), atol=1e-9)
    np.testing.assert_allclose(zz, z.ravel(), atol=1e-9)


def test_pixel_rays_pass_through_unprojected_points():
    cam = cv.Pinhole.from_fov_x(16, 12, 60.0)
    pose = cv.look_at_opengl([0, 4, 2], [0, 0, 0])
    rays = cv.pixel_rays_opengl(pose, cam)
    pts = cv.unproject_z_depth_opengl(np.full((12, 16), 2.0), pose, cam)
    d = pts - rays.origins
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(d, rays.directions, atol=1e-12)


def test_pinhole_fov():
    cam = cv.Pinhole.from_fov_x(256, 256, 40.0)
    assert cam.fl_x == pytest.approx(128 / np.tan(np.radians(20)))
    assert np.degrees(cam.camera_angle_x) == pytest.approx(40.0)
