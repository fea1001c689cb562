"""The two undistortion conventions of the pose stage's output against a closed form: known 3D
points seen through a distorted camera.

``images``: the written image is the undistorted pinhole's, so a blob drawn at a point's distorted
projection lands at its *pinhole* projection ``K X/Z``. ``rays``: the image is untouched and the
nerf stage's loader reads the lens back, so its ray through the distorted projection hits the point.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from nerf.data.loader import load_dataset
from pipeline.core import imageio
from pipeline.core.conventions import Pinhole, pixel_rays_opengl, project_opengl
from pipeline.core.distortion import Distortion, normalised_from_pixels, pixel_centres, undistort
from pipeline.pose.inputs import Frame, PoseInput
from pipeline.pose.output import Normalised, write_dataset

LENS = Distortion(k1=-0.3, k2=0.04, p1=0.002, p2=-0.0015)
CAM = Pinhole(70.0, 72.0, 40.5, 38.0, 80, 76, LENS)
# Points in front of the OpenGL camera at the origin (looking down -Z, +Y up),
# spread over the image.
POINTS = np.array(
    [[0.0, 0.0, -3.0], [0.9, 0.6, -2.5], [-1.0, 0.8, -3.0], [0.8, -0.9, -2.8], [-0.7, -0.7, -2.2]]
)
SIGMA_PX = 1.5


def ideal_pixels(points: np.ndarray, cam: Pinhole) -> np.ndarray:
    """``[n, 2]`` pinhole projections ``K X/Z`` (OpenCV image plane) of OpenGL-camera points."""
    x, y = points[:, 0] / -points[:, 2], -points[:, 1] / -points[:, 2]
    return np.stack([cam.fl_x * x + cam.cx, cam.fl_y * y + cam.cy], -1)


def distorted_blobs(points: np.ndarray, cam: Pinhole) -> np.ndarray:
    """``[h, w, 3]`` image of the distorted camera: a Gaussian blob (sigma SIGMA_PX on the ideal
    image) around every point, i.e. each pixel centre undistorted onto the ideal plane and the blobs
    evaluated there."""
    xy, _ = undistort(normalised_from_pixels(pixel_centres(cam), cam), cam.distortion)
    uv_ideal = np.stack(
        [xy[..., 0] * cam.fl_x + cam.cx, xy[..., 1] * cam.fl_y + cam.cy], -1
    )  # [h, w, 2]
    img = np.zeros(uv_ideal.shape[:2])
    for c in ideal_pixels(points, cam):
        img += np.exp(-np.sum((uv_ideal - c) ** 2, -1) / (2 * SIGMA_PX**2))
    return np.repeat(np.clip(img, 0, 1)[..., None], 3, -1)


def centroids(img: np.ndarray, near: np.ndarray, radius: float = 5.0) -> np.ndarray:
    """``[n, 2]`` intensity centroids of ``img`` (pixel centres at +0.5)
    within ``radius`` of each of ``near``."""
    g = img[..., 0] if img.ndim == 3 else img
    uv = pixel_centres(Pinhole(1, 1, 0, 0, g.shape[1], g.shape[0]))
    out = []
    for c in near:
        w = g * (np.linalg.norm(uv - c, axis=-1) < radius)
        out.append((uv * w[..., None]).sum((0, 1)) / w.sum())
    return np.array(out)


@pytest.fixture
def lens_dataset(tmp_path):
    """A one-view 'registered' input whose image and mask are the distorted blobs."""
    (tmp_path / "in").mkdir()
    img = distorted_blobs(POINTS, CAM)
    imageio.write_png(tmp_path / "in" / "a.png", img)
    imageio.write_png(tmp_path / "in" / "a_mask.png", img[..., 0])
    fr = Frame(
        "a.png",
        tmp_path / "in" / "a.png",
        "images/a.png",
        tmp_path / "in" / "a.png",
        tmp_path / "in" / "a_mask.png",
        None,
        "train",
    )
    inp = PoseInput(tmp_path / "in", [fr], None, {}, None)
    norm = Normalised(np.eye(4)[None], np.eye(4)[:3], 1.0, -np.ones(3) * 4, np.ones(3) * 4)
    return tmp_path, inp, fr, norm


def test_the_closed_form_itself_distinguishes_the_two_projections():
    # The check can fail: the lens moves the outer points by more than a pixel from K X/Z.
    uv_d, _ = project_opengl(POINTS, np.eye(4), CAM)
    assert np.linalg.norm(uv_d - ideal_pixels(POINTS, CAM), axis=1)[1:].min() > 1.0
    np.testing.assert_allclose(
        project_opengl(POINTS, np.eye(4), CAM.undistorted)[0], ideal_pixels(POINTS, CAM), atol=1e-12
    )
    # and the blobs of the distorted image sit at the distorted projections, not the ideal ones
    img = distorted_blobs(POINTS, CAM)
    assert np.linalg.norm(centroids(img, uv_d) - uv_d, axis=1).max() < 0.25
    assert np.linalg.norm(centroids(img, uv_d) - ideal_pixels(POINTS, CAM), axis=1)[1:].min() > 1.0


def test_images_mode_writes_the_undistorted_pinhole_image(lens_dataset):
    tmp, inp, fr, norm = lens_dataset
    out = tmp / "out"
    write_dataset(out, inp, [fr], norm, CAM, "images")
    t = json.loads((out / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and "k1" not in t
    assert t["undistorted_from"] == {"camera_model": "OPENCV", **LENS.as_json()}
    assert (t["fl_x"], t["fl_y"], t["cx"], t["cy"]) == (CAM.fl_x, CAM.fl_y, CAM.cx, CAM.cy)
    ideal = ideal_pixels(POINTS, CAM)
    img = imageio.read_image(out / t["frames"][0]["file_path"])
    assert np.linalg.norm(centroids(img, ideal) - ideal, axis=1).max() < 0.25
    mask = imageio.read_image(out / t["frames"][0]["mask_path"])
    assert np.linalg.norm(centroids(mask, ideal) - ideal, axis=1).max() < 0.25
    cam = load_dataset(out).splits["train"].cams[0]
    assert cam.distortion.is_identity  # downstream is a pinhole


def test_rays_mode_keeps_the_image_and_hands_the_lens_to_the_nerf_stage(lens_dataset):
    tmp, inp, fr, norm = lens_dataset
    out = tmp / "out"
    write_dataset(out, inp, [fr], norm, CAM, "rays")
    t = json.loads((out / "transforms.json").read_text())
    assert t["camera_model"] == "OPENCV" and {k: t[k] for k in LENS.as_json()} == LENS.as_json()
    assert (out / "images" / "a.png").read_bytes() == fr.src_image.read_bytes()
    views = load_dataset(out).splits["train"]
    cam = views.cams[0]
    assert cam.distortion == LENS
    # The loader's ray through each point's distorted projection passes through the point.
    uv_d, _ = project_opengl(POINTS, views.poses[0], cam)
    for p, uv in zip(POINTS, uv_d):
        shifted = cam._replace(
            w=1, h=1, cx=cam.cx - uv[0] + 0.5, cy=cam.cy - uv[1] + 0.5
        )  # pixel (0, 0) centre at uv
        d = pixel_rays_opengl(views.poses[0], shifted).directions[0, 0]
        miss = np.linalg.norm(np.cross(d, p)) / np.linalg.norm(
            p
        )  # sin of the angle between ray and point
        assert miss < 1e-9
        pinhole = pixel_rays_opengl(views.poses[0], shifted.undistorted).directions[0, 0]
        if (
            np.linalg.norm(uv - ideal_pixels(p[None], CAM)[0]) > 1.0
        ):  # the pinhole ray misses (the check can fail)
            assert np.linalg.norm(np.cross(pinhole, p)) / np.linalg.norm(p) > 1e-3
