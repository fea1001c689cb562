"""Intrinsics and poses that no camera has are refused where they are read, naming the file, the
frame and the problem (pipeline.core.conventions); rigid poses, also with 6-decimal rounding,
load."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nerf.config import DataConfig
from nerf.data.loader import load_dataset
from pipeline.core import conventions as cv
from pipeline.core.conventions import (
    CameraError,
    checked_world_from_cam,
    look_at_opengl,
    rotation_error,
)
from pipeline.pose import PoseError
from pipeline.pose.inputs import checked_image, discover

N_FRAMES, BAD = 4, 3  # the dataset's frames; the one a case spoils
W, H = 8, 6


def _poses() -> list[np.ndarray]:
    return [
        look_at_opengl([4.0 * math.cos(k), 4.0 * math.sin(k), 1.0], [0.0, 0.0, 0.0])
        for k in range(N_FRAMES)
    ]


def _nerfstudio_dataset(root: Path, frame_edit=None, top_edit=None) -> Path:
    """``N_FRAMES`` RGB views in a nerfstudio transforms.json;
    ``frame_edit`` changes frame ``BAD``."""
    (root / "images").mkdir(parents=True)
    frames = []
    for k, pose in enumerate(_poses()):
        Image.new("RGB", (W, H), (40 * k, 80, 120)).save(root / "images" / f"{k}.png")
        frames.append(
            {"file_path": f"images/{k}.png", "split": "train", "transform_matrix": pose.tolist()}
        )
    if frame_edit is not None:
        frame_edit(frames[BAD])
    meta = {
        "fl_x": 10.0,
        "fl_y": 10.0,
        "cx": W / 2,
        "cy": H / 2,
        "w": W,
        "h": H,
        "aabb": [[-1, -1, -1], [1, 1, 1]],
        "frames": frames,
    }
    if top_edit is not None:
        top_edit(meta)
    (root / "transforms.json").write_text(json.dumps(meta))  # NaN is written as the JSON token NaN
    return root


def _set(key, value):
    def edit(d):
        d[key] = value

    return edit


def _pose_edit(change):
    def edit(frame):
        m = np.array(frame["transform_matrix"])
        change(m)
        frame["transform_matrix"] = m.tolist()

    return edit


def _scale(m):
    m[:3, :3] *= 2.0


def _shear(m):
    m[:3, 0] += 0.3 * m[:3, 1]


def _nan(m):
    m[1, 3] = float("nan")


def _bottom(m):
    m[3] = [0.0, 0.0, 0.1, 1.0]


def _reflect(m):
    m[:3, 0] *= -1.0


@pytest.mark.parametrize(
    "edit, problem",
    [
        (_set("fl_x", 0.0), "focal lengths must be positive, got fl_x = 0.0"),
        (_set("fl_x", -10.0), "focal lengths must be positive, got fl_x = -10.0"),
        (_set("fl_y", float("nan")), r"intrinsics \['fl_y'\] are not finite"),
        (_set("cx", 9.5), r"principal point \(cx, cy\) = \(9.5, 3\) lies outside the 8 x 6 image"),
        (_set("cy", -1.0), r"principal point \(cx, cy\) = \(4, -1\) lies outside"),
        (_set("k1", float("nan")), r"intrinsics \['k1'\] are not finite"),
        (_pose_edit(_nan), r"transform_matrix is not finite \(entries \[\(1, 3\)\]"),
        (
            _pose_edit(_scale),
            r"rotation is not orthonormal \(\|R\^T R - I\| = 3, it carries a uniform scale of 2",
        ),
        (
            _pose_edit(_shear),
            r"rotation is not orthonormal \(\|R\^T R - I\| = 0.3.*scaled or sheared",
        ),
        (_pose_edit(_bottom), r"bottom row is \[0.0, 0.0, 0.1, 1.0\], not \[0, 0, 0, 1\]"),
        (_pose_edit(_reflect), r"rotation is a reflection \(det R = -1\)"),
        (
            _set("transform_matrix", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
            r"must be a 4x4 matrix, got shape \(3, 3\)",
        ),
    ],
    ids=[
        "fl_x=0",
        "negative-focal",
        "nan-focal",
        "cx-outside",
        "cy-outside",
        "nan-distortion",
        "nan-pose",
        "scaled-pose",
        "sheared-pose",
        "bottom-row",
        "reflection",
        "3x3-pose",
    ],
)
def test_loader_refuses_an_impossible_camera_naming_file_and_frame(tmp_path, edit, problem):
    root = _nerfstudio_dataset(tmp_path / "ds", frame_edit=edit)
    with pytest.raises(CameraError) as e:
        load_dataset(root, DataConfig(), splits=("train",))
    where = f"{root / 'transforms.json'}: frame {BAD} (images/{BAD}.png): "
    assert str(e.value).startswith(where)
    assert e.match(problem)


def test_a_non_integer_image_size_is_refused(tmp_path):
    root = _nerfstudio_dataset(tmp_path / "ds", top_edit=_set("w", 8.5))
    with pytest.raises(
        CameraError, match=r"frame 0 \(images/0.png\): image size must be whole pixels, got w = 8.5"
    ):
        load_dataset(root, DataConfig(), splits=("train",))


def test_blender_layout_names_its_split_file(tmp_path):
    root = tmp_path / "bl"
    (root / "train").mkdir(parents=True)
    frames = []
    for k, pose in enumerate(_poses()[:2]):
        Image.new("RGB", (W, H)).save(root / "train" / f"r_{k}.png")
        frames.append({"file_path": f"./train/r_{k}", "transform_matrix": pose.tolist()})
    frames[1]["transform_matrix"][0][0] = 5.0
    (root / "transforms_train.json").write_text(
        json.dumps({"camera_angle_x": 0.7, "frames": frames})
    )
    with pytest.raises(
        CameraError, match=r"transforms_train\.json: frame 1 \(\./train/r_1\): rotation is not"
    ):
        load_dataset(root, DataConfig(), splits=("train",))


@pytest.mark.parametrize("noise", [0.0, 1e-7, 1e-6])
def test_rigid_poses_and_rounded_ones_load_unchanged(tmp_path, noise):
    rng = np.random.default_rng(0)
    perturbed = [
        p + np.pad(noise * rng.standard_normal((3, 4)), ((0, 1), (0, 0))) for p in _poses()
    ]

    def edit(meta):
        for f, p in zip(meta["frames"], perturbed):
            f["transform_matrix"] = p.tolist()

    data = load_dataset(
        _nerfstudio_dataset(tmp_path / "ds", top_edit=edit), DataConfig(), splits=("train",)
    )
    np.testing.assert_array_equal(data.splits["train"].poses, np.stack(perturbed))  # accepted as is


# --- the checks themselves ------------------------------------------------------------------------


def test_rotation_error_is_zero_for_rotations_and_grows_with_scale():
    m = look_at_opengl([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert rotation_error(m[:3, :3]) < 1e-15
    assert rotation_error(1.1 * m[:3, :3]) == pytest.approx(0.21)  # 1.1^2 - 1
    np.testing.assert_array_equal(checked_world_from_cam(m.tolist(), "t.json: frame 0"), m)


@pytest.mark.parametrize(
    "matrix, match",
    [
        ("identity", "must be a 4x4 matrix"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, "x"]], "4x4 matrix of numbers"),
        (np.diag([1.0, 1.0, 1.0, 2.0]), r"bottom row is \[0.0, 0.0, 0.0, 2.0\]"),
        (np.diag([1.0, 1.0, float("inf"), 1.0]), r"not finite \(entries \[\(2, 2\)\]"),
        (
            np.diag([1.0, 1.0, 1.01, 1.0]),
            "scaled or sheared",
        ),  # one axis stretched: not a uniform scale
    ],
)
def test_checked_world_from_cam_refuses_what_is_not_a_rigid_pose(matrix, match):
    with pytest.raises(CameraError, match=match) as e:
        checked_world_from_cam(matrix, "t.json: frame 2 (a.png)")
    assert str(e.value).startswith("t.json: frame 2 (a.png): ")


@pytest.mark.parametrize(
    "meta, match",
    [
        ({"fl_x": 10.0, "cx": float("inf")}, r"intrinsics \['cx'\] are not finite"),
        ({"fl_x": 10.0, "cx": 33.0}, "principal point"),
        (
            {"fl_x": 10.0, "w": 64, "h": 64, "cx": 40.0, "cy": 40.0},
            None,
        ),  # inside the JSON's 64 x 64 image
        ({"fl_x": 10.0, "p2": "big"}, "must be numbers"),
        ({"fl_x": 10.0, "w": 32, "h": 0}, "image size must be positive"),
    ],
)
def test_intrinsics_checks(meta, match):
    if match is None:
        cam = cv.intrinsics_from_json(meta, None, 32, 32, "t.json")
        assert (cam.cx, cam.cy) == (20.0, 20.0)  # resized to the 32 x 32 image
        return
    with pytest.raises(CameraError, match=match):
        cv.intrinsics_from_json(meta, None, 32, 32, "t.json")


# --- the pose stage reads through the same checks -------------------------------------------------


def test_pose_stage_refuses_a_bad_true_pose_naming_the_frame(tmp_path):
    root = _nerfstudio_dataset(tmp_path / "ds", frame_edit=_pose_edit(_scale))
    with pytest.raises(
        CameraError, match=rf"transforms\.json: frame {BAD} \(images/{BAD}\.png\): rotation is not"
    ):
        discover(root)


def test_pose_stage_checks_images_with_the_one_reader(tmp_path):
    im = Image.new("P", (W, H))
    im.putpalette([255, 0, 0])
    im.save(tmp_path / "p.png")
    img = checked_image(tmp_path / "p.png")
    assert img.shape[:2] == (H, W) and np.allclose(
        img[0, 0, :3], [1.0, 0.0, 0.0]
    )  # the palette's red
    (tmp_path / "bad.png").write_bytes(b"nope")
    with pytest.raises(PoseError, match=r"bad\.png: unreadable image"):
        checked_image(tmp_path / "bad.png")
