"""Conventions across layouts (issue 18): one synth scene written the way each tool writes it loads
to the same rays (max direction difference < 1e-6, same origins), and what each layout adds is
read."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from nerf.data.loader import load_dataset
from pipeline.core.colmap_io import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    qvec_from_rotation,
)
from pipeline.core.conventions import opencv_from_opengl, pixel_rays_opengl
from pipeline.core.errors import DatasetError
from synth.layouts import write_blender_layout, write_nerfstudio_layout
from tests.helpers import write_colmap_model


def _ngp_layout(src: Path, dst: Path) -> Path:
    """instant-ngp's transforms.json: no split lists, ``./``-relative paths, aabb_scale,
    scale/offset, sharpness."""
    t = json.loads((src / "transforms.json").read_text())
    shutil.copytree(src / "images", dst / "images")
    frames = [
        {
            "file_path": f"./{f['file_path']}",
            "sharpness": 100.0 + k,
            "transform_matrix": f["transform_matrix"],
        }
        for k, f in enumerate(t["frames"])
    ]
    keys = {
        k: t[k]
        for k in ("camera_angle_x", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2")
    }
    (dst / "transforms.json").write_text(
        json.dumps(
            {**keys, "aabb_scale": 2, "scale": 0.5, "offset": [0.5, 0.4, 0.5], "frames": frames}
        )
    )
    return dst


def _colmap_layout(src: Path, dst: Path, ext: str) -> Path:
    """A COLMAP model of the true cameras (PINHOLE), in ``dst/sparse/0``,
    images in ``dst/images``."""
    t = json.loads((src / "transforms.json").read_text())
    shutil.copytree(src / "images", dst / "images")
    cam = ColmapCamera(1, "PINHOLE", t["w"], t["h"], (t["fl_x"], t["fl_y"], t["cx"], t["cy"]))
    images = {}
    for k, f in enumerate(t["frames"], 1):
        cam_from_world = np.linalg.inv(opencv_from_opengl(np.asarray(f["transform_matrix"])))
        images[k] = ColmapImage(
            k,
            qvec_from_rotation(cam_from_world[:3, :3]),
            cam_from_world[:3, 3],
            1,
            Path(f["file_path"]).name,
        )
    write_colmap_model(
        ColmapModel({1: cam}, images, np.zeros((0, 3)), np.zeros((0, 3), np.uint8)),
        dst / "sparse" / "0",
        ext,
    )
    return dst


def _rays_by_name(data) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for views in data.splits.values():
        for name, pose, cam in zip(views.names, views.poses, views.cams):
            r = pixel_rays_opengl(pose, cam)
            out[Path(name).name.split(".")[0]] = (r.origins, r.directions)
    return out


@pytest.mark.parametrize(
    "layout", ["blender", "nerfstudio", "instant-ngp", "colmap-bin", "colmap-txt"]
)
def test_every_layout_loads_to_the_same_rays(tiny_sphere, tmp_path, layout):
    dst = tmp_path / layout
    if layout == "blender":
        write_blender_layout(tiny_sphere, dst)
    elif layout == "nerfstudio":
        write_nerfstudio_layout(tiny_sphere, dst)
    elif layout == "instant-ngp":
        _ngp_layout(tiny_sphere, dst)
    else:
        _colmap_layout(tiny_sphere, dst, layout.split("-")[1])
    ours, theirs = _rays_by_name(load_dataset(tiny_sphere)), _rays_by_name(load_dataset(dst))
    if layout == "blender":  # r_<k> per split: match them through the split lists
        t = json.loads((tiny_sphere / "transforms.json").read_text())
        ours = {
            f"{s}/r_{k}": ours[Path(n).stem]
            for s in ("train", "val", "test")
            for k, n in enumerate(t[f"{s}_filenames"])
        }
        theirs = {}
        data = load_dataset(dst)
        for s, views in data.splits.items():
            for name, pose, cam in zip(views.names, views.poses, views.cams):
                r = pixel_rays_opengl(pose, cam)
                theirs[f"{s}/{Path(name).name}"] = (r.origins, r.directions)
    assert sorted(theirs) == sorted(ours)
    d_dir = max(np.abs(theirs[k][1] - ours[k][1]).max() for k in ours)
    d_org = max(np.abs(theirs[k][0] - ours[k][0]).max() for k in ours)
    print(
        f"{layout}: {len(ours)} views, max direction difference {d_dir:.1e}, "
        f"max origin difference {d_org:.1e}"
    )
    assert d_dir < 1e-6 and d_org < 1e-9, (d_dir, d_org)


def test_colmap_layout_takes_nerfstudio_split_lists(tiny_sphere, tmp_path):
    dst = _colmap_layout(tiny_sphere, tmp_path / "c", "bin")
    (dst / "train_list.txt").write_text("r_000.png\nr_001.png\n")
    (dst / "val_list.txt").write_text("r_002.png\n")
    (dst / "test_list.txt").write_text("r_003.png\n")
    data = load_dataset(dst)
    assert data.layout == "colmap"
    assert [Path(n).name for n in data.splits["train"].names] == ["r_000.png", "r_001.png"]
    assert len(data.splits["val"]) == len(data.splits["test"]) == 1


def test_colmap_layout_without_images_is_refused(tiny_sphere, tmp_path):
    dst = _colmap_layout(tiny_sphere, tmp_path / "c", "txt")
    shutil.rmtree(dst / "images")
    with pytest.raises(DatasetError, match="no images folder"):
        load_dataset(dst)


def test_ngp_box_bounds_the_scene_without_silhouettes(tiny_sphere, tmp_path):
    dst = _ngp_layout(tiny_sphere, tmp_path / "ngp")
    t = json.loads((dst / "transforms.json").read_text())
    rng = np.random.default_rng(0)
    for f in t["frames"]:  # opaque images over a textured backdrop: no silhouettes to carve
        from PIL import Image

        p = dst / f["file_path"]
        rgba = np.asarray(Image.open(p).convert("RGBA"), np.float32) / 255
        noise = rng.uniform(0, 1, rgba[..., :3].shape)
        rgb = rgba[..., :3] * rgba[..., 3:] + noise * (1 - rgba[..., 3:])
        Image.fromarray((rgb * 255 + 0.5).astype(np.uint8)).save(p)
    data = load_dataset(dst)
    assert data.box_source == "ngp_aabb_scale"
    # aabb_scale 2 at scale 0.5, offset (0.5, 0.4, 0.5): x in [(0.5 - 1 - 0.5) / 0.5,
    # (0.5 + 1 - 0.5) / 0.5] = [-2, 2]
    np.testing.assert_allclose(data.box.lo, [-2.0, -1.8, -2.0])
    np.testing.assert_allclose(data.box.hi, [2.0, 2.2, 2.0])


FISHEYE = {"k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": -0.0003}


def _fisheye_copy(src: Path, dst: Path, keys: dict) -> Path:
    shutil.copytree(src, dst)
    t = json.loads((dst / "transforms.json").read_text())
    t = {
        k: v
        for k, v in t.items()
        if k not in ("k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "is_fisheye")
    }
    (dst / "transforms.json").write_text(json.dumps({**t, **keys}))
    return dst


@pytest.mark.parametrize(
    "keys", [{"camera_model": "OPENCV_FISHEYE", **FISHEYE}, {"is_fisheye": True, **FISHEYE}]
)
def test_fisheye_rays_land_on_their_pixels_through_opencv(tiny_sphere, tmp_path, keys):
    """nerfstudio's OPENCV_FISHEYE and instant-ngp's is_fisheye: each pixel's ray, projected back by
    OpenCV's own fisheye model, lands on that pixel's centre;
    a COLMAP OPENCV_FISHEYE model gives the same rays."""
    cv2 = pytest.importorskip(
        "cv2", reason="OpenCV (opencv-python-headless) is the oracle; not installed"
    )
    from pipeline.core.conventions import opencv_from_opengl

    data = load_dataset(_fisheye_copy(tiny_sphere, tmp_path / "fe", keys))
    pose, cam = data.splits["train"].poses[0], data.splits["train"].cams[0]
    r = pixel_rays_opengl(pose, cam)
    w2c = np.linalg.inv(opencv_from_opengl(pose))
    p = (r.origins + 2.0 * r.directions).reshape(-1, 3) @ w2c[:3, :3].T + w2c[
        :3, 3
    ]  # OpenCV camera frame
    k = np.array([[cam.fl_x, 0, cam.cx], [0, cam.fl_y, cam.cy], [0, 0, 1]])
    uv, _ = cv2.fisheye.projectPoints(
        p[:, None], np.zeros(3), np.zeros(3), k, np.array(list(FISHEYE.values()))
    )
    i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5, indexing="xy")
    assert np.abs(uv[:, 0] - np.stack([i, j], -1).reshape(-1, 2)).max() < 1e-6

    t = json.loads((tiny_sphere / "transforms.json").read_text())
    dst = _colmap_layout(tiny_sphere, tmp_path / "col", "txt")
    model_dir = dst / "sparse" / "0"
    line = (model_dir / "cameras.txt").read_text().split()
    params = [t["fl_x"], t["fl_y"], t["cx"], t["cy"], *FISHEYE.values()]
    (model_dir / "cameras.txt").write_text(
        f"{line[0]} OPENCV_FISHEYE {line[2]} {line[3]} {' '.join(map(repr, params))}\n"
    )
    ours, theirs = _rays_by_name(data), _rays_by_name(load_dataset(dst))
    assert max(np.abs(theirs[n][1] - ours[n][1]).max() for n in ours) < 1e-6


def test_unsupported_fisheye_models_are_refused_naming_the_file(tiny_sphere, tmp_path):
    dst = _fisheye_copy(tiny_sphere, tmp_path / "fe", {"camera_model": "FISHEYE624"})
    with pytest.raises(
        Exception, match=r"transforms.json.*pipeline/core/distortion.py implements OPENCV_FISHEYE"
    ):
        load_dataset(dst)


def test_depth_files_name_only_float_npy(tiny_sphere, tmp_path):
    """evaluate reads Views.depth_files with np.load: a nerfstudio PNG depth is not one of them."""
    from pipeline.core.depthio import read_depth

    dst = tmp_path / "ns"
    write_nerfstudio_layout(tiny_sphere, dst)
    assert load_dataset(tiny_sphere).splits["train"].depth_files[0].endswith(".npy")
    ns_data = load_dataset(dst)
    assert ns_data.splits["train"].depth_files[0] is None
    t = json.loads((dst / "transforms.json").read_text())
    name = Path(ns_data.splits["train"].names[0]).stem
    z = read_depth(dst / "depth" / f"{name}.png", t["depth_unit_scale_factor"])
    z_true = np.load(tiny_sphere / "depth" / f"{name}.npy")
    assert np.abs(z - z_true).max() <= 0.5e-3 + 1e-6
