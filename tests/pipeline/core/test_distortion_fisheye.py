"""The OpenCV fisheye (equidistant) model in pipeline.core.distortion: closed forms, its inverse,
its Jacobian, OpenCV's own cv2.fisheye as the oracle (where cv2 is installed), and what it
refuses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.conventions import Pinhole, intrinsics_from_json
from pipeline.core.distortion import (
    CameraError,
    FisheyeDistortion,
    check_invertible,
    distort,
    distortion_from_json,
    distortion_jacobian,
    undistort,
)

D = FisheyeDistortion(0.05, -0.01, 0.002, -0.0003)


def test_equidistant_closed_form():
    # k = 0: x_d = atan(r) / r * x; at r = 1 (45 degrees) theta_d = pi / 4
    np.testing.assert_allclose(
        distort(np.array([1.0, 0.0]), FisheyeDistortion()), [math.pi / 4, 0.0], atol=1e-15
    )
    np.testing.assert_allclose(distort(np.array([0.0, 0.0]), D), [0.0, 0.0])
    theta = math.atan(math.hypot(0.3, -0.4))
    td = theta * (1 + D.k1 * theta**2 + D.k2 * theta**4 + D.k3 * theta**6 + D.k4 * theta**8)
    np.testing.assert_allclose(
        distort(np.array([0.3, -0.4]), D), np.array([0.3, -0.4]) * td / 0.5, rtol=1e-14
    )
    assert not FisheyeDistortion().is_identity  # equidistant is not a pinhole


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 0.5, 2.0, 8.0])
def test_round_trip_and_jacobian(scale):
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(200, 2)) * scale
    back, ok = undistort(distort(xy, D), D)
    assert ok.all()
    np.testing.assert_allclose(back, xy, rtol=1e-8, atol=1e-12)
    h = 1e-6 * max(scale, 1e-3)
    num = np.stack(
        [
            (distort(xy + [h, 0], D) - distort(xy - [h, 0], D)) / (2 * h),
            (distort(xy + [0, h], D) - distort(xy - [0, h], D)) / (2 * h),
        ],
        -1,
    )
    np.testing.assert_allclose(distortion_jacobian(xy, D), num, atol=1e-5)


def test_matches_opencv_fisheye():
    cv2 = pytest.importorskip(
        "cv2", reason="OpenCV (opencv-python-headless) is the oracle; not installed"
    )
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1.5, 1.5, (100, 1, 2))
    k = np.array(D, np.float64)
    ref = cv2.fisheye.distortPoints(xy, np.eye(3), k)  # normalised in, normalised out with K = I
    np.testing.assert_allclose(distort(xy[:, 0], D), ref[:, 0], atol=1e-9)


def test_json_and_colmap_give_the_fisheye():
    where = "transforms.json"
    assert distortion_from_json(
        {"camera_model": "OPENCV_FISHEYE", "k1": 0.1}, None, where
    ) == FisheyeDistortion(0.1)
    assert distortion_from_json({"is_fisheye": True, "k2": 0.2}, None, where) == FisheyeDistortion(
        0, 0.2
    )
    with pytest.raises(CameraError, match="tangential"):
        distortion_from_json({"is_fisheye": True, "p1": 0.01}, None, where)
    with pytest.raises(CameraError, match="OPENCV_FISHEYE"):
        distortion_from_json({"camera_model": "THIN_PRISM_FISHEYE"}, None, where)
    from pipeline.core.distortion import Distortion

    assert Distortion.from_colmap(
        "OPENCV_FISHEYE", [1, 1, 1, 1, 0.1, 0.2, 0.3, 0.4]
    ) == FisheyeDistortion(0.1, 0.2, 0.3, 0.4)


def test_a_180_degree_field_of_view_is_refused():
    cam = intrinsics_from_json(
        {"fl_x": 100.0, "w": 200, "h": 200, "camera_model": "OPENCV_FISHEYE"}, None, 200, 200, "t"
    )
    assert (
        cam.distortion == FisheyeDistortion()
    )  # the corner is at theta = sqrt(2) rad: 81 degrees, fine
    wide = Pinhole(
        40.0, 40.0, 100.0, 100.0, 200, 200, FisheyeDistortion()
    )  # corner theta 3.5 rad > pi / 2
    with pytest.raises(CameraError, match="not one to one"):
        check_invertible(wide, wide.distortion, "wide")
