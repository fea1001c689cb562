"""The pure COLMAP reader/writer, the depth PNGs and instant-ngp's box (pipeline.core: colmap_io,
depthio, interop), with hand-worked values."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.colmap_io import (
    ColmapCamera,
    ColmapFormatError,
    ColmapImage,
    ColmapModel,
    qvec_from_rotation,
    read_model,
    rotation_from_qvec,
)
from pipeline.core.depthio import DepthFileError, depth_png_unit, read_depth, write_depth_png
from pipeline.core.interop import box_from_ngp, ngp_aabb_scale
from tests.helpers import random_rotation, write_colmap_model


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r = random_rotation(rng)
        np.testing.assert_allclose(rotation_from_qvec(qvec_from_rotation(r)), r, atol=1e-12)
    # a half turn about z: q = (0, 0, 0, 1)
    np.testing.assert_allclose(
        qvec_from_rotation(np.diag([-1.0, -1.0, 1.0])), [0, 0, 0, 1], atol=1e-12
    )


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_model_round_trip(tmp_path, ext):
    rng = np.random.default_rng(1)
    cams = {
        1: ColmapCamera(
            1, "OPENCV", 640, 480, (500.0, 501.0, 320.5, 240.25, 0.1, -0.01, 1e-3, -2e-3)
        ),
        2: ColmapCamera(2, "SIMPLE_RADIAL", 100, 80, (90.0, 50.0, 40.0, 0.05)),
    }
    imgs = {
        k: ColmapImage(
            k,
            qvec_from_rotation(random_rotation(rng)),
            rng.normal(size=3),
            1 + k % 2,
            f"sub/im {k}.jpg",
        )
        for k in (3, 7, 9)
    }
    model = ColmapModel(
        cams, imgs, rng.normal(size=(5, 3)), rng.integers(0, 256, (5, 3)).astype(np.uint8)
    )
    write_colmap_model(model, tmp_path, ext)
    back = read_model(tmp_path)
    assert back.cameras == cams
    for k, im in imgs.items():
        assert back.images[k].name == im.name and back.images[k].camera_id == im.camera_id
        np.testing.assert_array_equal(back.images[k].qvec, im.qvec)
        np.testing.assert_array_equal(back.images[k].tvec, im.tvec)
    np.testing.assert_array_equal(back.points, model.points)
    np.testing.assert_array_equal(back.colours, model.colours)


def test_world_from_cam_inverts_cam_from_world():
    r = random_rotation(np.random.default_rng(2))
    im = ColmapImage(1, qvec_from_rotation(r), np.array([1.0, 2.0, 3.0]), 1, "a.png")
    m = im.world_from_cam
    np.testing.assert_allclose(m[:3, :3] @ r, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        r @ m[:3, 3] + im.tvec, 0, atol=1e-12
    )  # the centre maps to the camera origin


def test_bad_models_name_the_file(tmp_path):
    with pytest.raises(ColmapFormatError, match="no COLMAP model"):
        read_model(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 10 10 5.0 5.0\n")  # PINHOLE needs 4 params
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(ColmapFormatError, match=r"cameras.txt.*PINHOLE has 4 parameters"):
        read_model(tmp_path)


def test_depth_png_in_millimetres(tmp_path):
    z = np.array([[0.0, 1.2345], [3.0004, 65.535]])
    assert depth_png_unit(z.max()) == 1e-3
    write_depth_png(tmp_path / "d.png", z, 1e-3)
    back = read_depth(tmp_path / "d.png", 1e-3)
    np.testing.assert_allclose(
        back, [[0.0, 1.234], [3.0, 65.535]], atol=1e-6
    )  # 1.2345 -> 1234 (round half even)
    from PIL import Image

    with Image.open(tmp_path / "d.png") as im:
        assert np.asarray(im).dtype == np.uint16 and np.asarray(im)[1, 1] == 65535
    assert depth_png_unit(70.0) == pytest.approx(1e-2) and depth_png_unit(700.0) == pytest.approx(
        1e-1
    )
    with pytest.raises(DepthFileError, match="do not fit"):
        write_depth_png(tmp_path / "far.png", z * 10, 1e-3)


def test_ngp_aabb_scale_and_box():
    # half-side 1 at scale 0.33: 2 * 0.33 * 1 = 0.66 <= 1; half-side 2: 1.32 -> 2;
    # 100: 66 -> 128 (the cap)
    assert ngp_aabb_scale([-1, -1, -1], [1, 0.5, 1]) == 1
    assert ngp_aabb_scale([-2, 0, 0], [0, 0, 0]) == 2
    assert ngp_aabb_scale([-1000, 0, 0], [0, 0, 0]) == 128
    assert box_from_ngp({}) is None
    lo, hi = box_from_ngp(
        {"aabb_scale": 1}
    )  # defaults: scale 0.33, offset 0.5 -> half-side 0.5 / 0.33
    np.testing.assert_allclose(hi, 0.5 / 0.33) and np.testing.assert_allclose(lo, -0.5 / 0.33)
    with pytest.raises(ValueError, match="not an instant-ngp box"):
        box_from_ngp({"aabb_scale": 1, "scale": 0})
