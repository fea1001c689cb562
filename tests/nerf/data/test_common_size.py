"""Views of several sizes in one split: turned and resampled without changing what pixels see."""

from __future__ import annotations

import numpy as np
import pytest

from nerf.data.common_size import common_size, quarter_turn, to_size
from pipeline.core.conventions import Pinhole, look_at_opengl, pixel_rays_opengl
from pipeline.core.distortion import Distortion

CAM = Pinhole(50.0, 52.0, 19.0, 13.0, 40, 30)  # off-centre principal point, two focal lengths


def test_a_quarter_turn_keeps_every_pixel_ray():
    pose = look_at_opengl([1.0, -3.0, 0.5], [0.0, 0.2, 0.0])
    img = np.random.default_rng(0).random((30, 40, 1))
    t_img, t_pose, t_cam = quarter_turn(img, pose, CAM)
    assert t_img.shape == (40, 30, 1) and (t_cam.w, t_cam.h) == (30, 40)
    d = pixel_rays_opengl(pose, CAM).directions  # [30, 40, 3]
    t_d = pixel_rays_opengl(t_pose, t_cam).directions  # [40, 30, 3]
    # the pixel (row i', col j') of the turned image is (row j', col w - 1 - i') of the original
    np.testing.assert_allclose(t_d, np.rot90(d, 1), atol=1e-12)
    np.testing.assert_array_equal(t_img, np.rot90(img, 1))


def test_tangential_lenses_are_not_turned_but_resampled():
    cam = CAM._replace(distortion=Distortion(k1=0.1, p1=0.01))
    with pytest.raises(ValueError, match="tangential"):
        quarter_turn(np.zeros((30, 40, 1)), np.eye(4), cam)
    img, _, out, done = to_size(np.ones((30, 40, 4), np.float32), np.eye(4), cam, 40, 30)
    assert img.shape == (40, 30, 4) and done.startswith("resampled from 40x30")
    assert (out.w, out.h) == (30, 40) and out.distortion == cam.distortion


def test_to_size_turns_portrait_into_landscape_and_resizes_the_rest():
    img = np.ones((40, 30, 4), np.float32)
    out, _, cam, done = to_size(img, np.eye(4), CAM._replace(w=30, h=40), 30, 40)
    assert out.shape == (30, 40, 4) and done == "turned a quarter"
    out, _, cam, done = to_size(
        np.ones((15, 20, 4), np.float32), np.eye(4), CAM.resized(20, 15), 30, 40
    )
    assert out.shape == (30, 40, 4) and "resampled from 20x15" in done
    assert cam.fl_x == pytest.approx(CAM.fl_x) and cam.cx == pytest.approx(CAM.cx)
    assert to_size(np.ones((30, 40, 4)), np.eye(4), CAM, 30, 40)[3] == ""


def test_common_size_is_the_majority():
    assert common_size([(30, 40), (40, 30), (30, 40)]) == (30, 40)
