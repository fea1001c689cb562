"""The OpenCV distortion model: closed forms, round trips, and refusal of models that fold."""

import numpy as np
import pytest

from pipeline.core.conventions import CameraError, Pinhole, pixel_directions_opengl
from pipeline.core.distortion import (
    Distortion,
    check_invertible,
    distort,
    distorted_from_pinhole,
    distortion_from_json,
    distortion_jacobian,
    ideal_coverage,
    normalised_from_pixels,
    pixel_centres,
    undistort,
    undistort_image,
)

CAM = Pinhole(220.0, 230.0, 129.0, 126.0, 256, 256)
PHONE = Distortion(k1=-0.12, k2=0.03, p1=0.001, p2=-0.0015)


def test_closed_form_radial_point():
    # (0.5, 0): r2 = 0.25, radial = 1 + k1/4 + k2/16; p2 adds p2 (r2 + 2 x^2) = 0.75 p2 to x,
    # p1 r2 to y
    d = Distortion(k1=-0.2, k2=0.08, p1=0.01, p2=0.02)
    out = distort(np.array([0.5, 0.0]), d)
    assert out[0] == pytest.approx(0.5 * (1 - 0.05 + 0.005) + 0.75 * 0.02)
    assert out[1] == pytest.approx(0.01 * 0.25)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.6, 0.6, (50, 2))
    d = Distortion(k1=-0.2, k2=0.05, k3=0.01, k4=-0.002, p1=0.003, p2=-0.004)
    j = distortion_jacobian(xy, d)
    eps = 1e-6
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = eps
        num = (distort(xy + step, d) - distort(xy - step, d)) / (2 * eps)
        np.testing.assert_allclose(j[:, :, axis], num, atol=1e-7)


def test_undistort_inverts_distort_over_the_image():
    xy_d = normalised_from_pixels(pixel_centres(CAM), CAM)
    xy, ok = undistort(xy_d, PHONE)
    assert ok.all()
    np.testing.assert_allclose(distort(xy, PHONE), xy_d, atol=1e-9)
    # barrel distortion pulls the corners in: the ideal corner lies farther out than the pixel
    assert np.linalg.norm(xy[0, 0]) > np.linalg.norm(xy_d[0, 0])


def test_identity_is_the_pinhole():
    v = pixel_directions_opengl(CAM._replace(distortion=Distortion()))
    np.testing.assert_allclose(v, pixel_directions_opengl(CAM.undistorted))


def test_directions_reproject_to_their_pixels():
    v = pixel_directions_opengl(CAM._replace(distortion=PHONE))  # [h, w, 3] z = -1
    xy = np.stack([v[..., 0], -v[..., 1]], -1)  # OpenCV plane
    uv = distort(xy, PHONE) * [CAM.fl_x, CAM.fl_y] + [CAM.cx, CAM.cy]
    np.testing.assert_allclose(uv, pixel_centres(CAM), atol=1e-6)


def test_folding_barrel_is_refused():
    strong = Distortion(k1=-0.9)  # x (1 - 0.9 r^2) turns back at r = 0.61 < the corner's ~0.8
    with pytest.raises(CameraError, match="not one to one"):
        check_invertible(CAM, strong, "transforms.json")
    check_invertible(CAM, PHONE, "transforms.json")  # a phone's lens passes


def test_json_reading_checks_values_and_models():
    assert distortion_from_json({"k1": -0.1, "p2": 0.002}, None, "t") == Distortion(
        k1=-0.1, p2=0.002
    )
    assert distortion_from_json({"k1": -0.1}, {"k1": 0.05}, "t").k1 == 0.05
    with pytest.raises(CameraError, match="not finite"):
        distortion_from_json({"k1": float("nan")}, None, "t")
    with pytest.raises(
        CameraError, match="OPENCV_FISHEYE"
    ):  # the one fisheye model implemented (issue 18)
        distortion_from_json({"camera_model": "FISHEYE624"}, None, "t")


def test_colmap_parameters():
    assert Distortion.from_colmap("SIMPLE_RADIAL", [200, 128, 128, -0.1]) == Distortion(k1=-0.1)
    assert Distortion.from_colmap(
        "OPENCV", [200, 201, 128, 128, -0.1, 0.02, 0.001, 0.002]
    ) == Distortion(k1=-0.1, k2=0.02, p1=0.001, p2=0.002)


def test_resampling_round_trip_of_a_smooth_image():
    # a smooth image of the ideal plane, seen through the lens and undistorted back, is itself again
    lo_x, hi_x, lo_y, hi_y = ideal_coverage(CAM, PHONE)
    half = max(-lo_x, hi_x, -lo_y, hi_y) * 1.05
    wide = Pinhole(256 / (2 * half), 256 / (2 * half), 128.0, 128.0, 256, 256)

    def scene(xy):
        return np.stack(
            [np.sin(3 * xy[..., 0]) + 1, np.cos(2 * xy[..., 1]) + 1, xy[..., 0] * xy[..., 1] + 1],
            -1,
        )

    ideal = scene(normalised_from_pixels(pixel_centres(wide), wide)).astype(np.float32)
    seen = distorted_from_pinhole(ideal, wide, CAM, PHONE, sub=1)
    xy, _ = undistort(normalised_from_pixels(pixel_centres(CAM), CAM), PHONE)
    np.testing.assert_allclose(seen, scene(xy), atol=2e-3)
    back = undistort_image(seen, CAM, PHONE)
    inner = (slice(32, -32), slice(32, -32))
    truth = scene(normalised_from_pixels(pixel_centres(CAM), CAM))
    np.testing.assert_allclose(back[inner], truth[inner], atol=5e-3)


def test_cameras_read_from_json_carry_their_distortion_into_projection():
    from pipeline.core.conventions import (
        intrinsics_from_json,
        look_at_opengl,
        project_opengl,
    )
    from tests.helpers import unproject_z_depth_opengl

    meta = {
        "fl_x": 220.0,
        "fl_y": 230.0,
        "cx": 129.0,
        "cy": 126.0,
        "w": 256,
        "h": 256,
        **PHONE.as_json(),
    }
    cam = intrinsics_from_json(meta, None, 256, 256, "t")
    assert cam.distortion == PHONE and cam.undistorted.distortion.is_identity
    assert (
        cam.downscaled(2).distortion == PHONE
    )  # distortion acts on the normalised plane: scale-free
    pose = look_at_opengl((0, -3, 1), (0, 0, 0))
    pts = unproject_z_depth_opengl(np.full((256, 256), 2.0), pose, cam)
    uv, z = project_opengl(pts.reshape(-1, 3), pose, cam)
    np.testing.assert_allclose(uv.reshape(256, 256, 2), pixel_centres(cam), atol=1e-6)
    np.testing.assert_allclose(z, 2.0)
    with pytest.raises(CameraError, match="t: the lens distortion"):
        intrinsics_from_json({**meta, "k1": -0.9}, None, 256, 256, "t")
