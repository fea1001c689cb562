"""Capture realism rendered: lens distortion, background geometry, motion blur and defocus, each
checked against the truth synth knows (the unit sphere, the ground plane, closed forms), and the
capture scene's delivery as a bare JPG folder with the truth apart."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.core import imageio
from pipeline.core.conventions import intrinsics_from_json, project_opengl
from synth.artefacts import CaptureSpec, shutter_poses, view_captures
from synth.dataset import RenderConfig, prepare, synthesize
from synth.scene import MaterialSpec, MeshSpec, get_scene
from tests.helpers import load_transforms, synth_argv, unproject_z_depth_opengl

BARREL = (-0.15, 0.02, 0.002, -0.001)


@pytest.fixture(scope="module")
def distorted_sphere(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist") / "sphere"
    synthesize(
        "sphere", out, RenderConfig(res=64, views=3, spp=8, capture=CaptureSpec(distortion=BARREL))
    )
    return out


def test_distorted_truth_lies_on_the_sphere(distorted_sphere):
    t = load_transforms(distorted_sphere)
    assert t["camera_model"] == "OPENCV" and t["k1"] == BARREL[0] and t["p2"] == BARREL[3]
    for f in t["frames"]:
        cam = intrinsics_from_json(t, f, 64, 64, "t")
        assert cam.distortion.k1 == BARREL[0]
        z = np.load(distorted_sphere / f["depth_npy_path"])
        pts = unproject_z_depth_opengl(z, np.array(f["transform_matrix"]), cam)[z > 0]
        np.testing.assert_allclose(
            np.linalg.norm(pts, axis=-1), 1.0, atol=3e-3
        )  # the unit sphere's radius
        # ... and read as a pinhole, the same depth misses the sphere: the distortion matters
        pin = unproject_z_depth_opengl(z, np.array(f["transform_matrix"]), cam.undistorted)[z > 0]
        assert np.abs(np.linalg.norm(pin, axis=-1) - 1.0).max() > 0.009  # 3x the tolerance above


def test_distorted_image_agrees_with_its_mask(distorted_sphere):
    # the image is resampled from a wider film, the mask ray-cast:
    # both must put the sphere in the same place
    t = load_transforms(distorted_sphere)
    for f in t["frames"]:
        alpha = imageio.read_image(distorted_sphere / f["file_path"])[..., 3]
        mask = imageio.read_image(distorted_sphere / f["mask_path"])[..., 0] > 0.5
        assert np.abs(alpha - mask).mean() < 0.02  # silhouette pixels only
        assert ((alpha > 0.5) == mask).mean() > 0.985


def test_truth_keeps_the_distorted_camera_and_its_pinhole(distorted_sphere):
    meta = json.loads((distorted_sphere / "meta.json").read_text())
    cam = meta["camera"]
    assert cam["model"] == "OPENCV" and cam["k2"] == BARREL[1]
    assert (
        cam["undistorted_pinhole"]["fl_x"] == cam["fl_x"] and "k1" not in cam["undistorted_pinhole"]
    )
    assert cam["film"]["w"] > 2 * 64  # the wider, denser ideal film it was resampled from
    assert meta["capture"]["spec"]["distortion"] == list(BARREL)


def test_folding_lens_is_refused_before_rendering():
    with pytest.raises(ValueError, match="not one to one"):
        prepare(
            "sphere", RenderConfig(res=64, views=2, capture=CaptureSpec(distortion=(-0.9, 0, 0, 0)))
        )


def test_background_geometry_is_outside_the_aabb_and_the_masks(tmp_path):
    base = get_scene("sphere")
    scene = dataclasses.replace(
        base,
        meshes=(
            *base.meshes,
            MeshSpec(
                shape="plane",
                material="floor",
                scale=(6, 6, 1),
                translate=(0, 0, -1.0),
                role="background",
            ),
        ),
        materials={**base.materials, "floor": MaterialSpec(color=(0.4, 0.4, 0.4))},
    )
    out = tmp_path / "ground"
    synthesize(scene, out, RenderConfig(res=48, views=3, spp=4))
    t = load_transforms(out)
    lo, hi = np.array(t["aabb"])
    np.testing.assert_allclose(lo, -1.0, atol=2e-3) and np.testing.assert_allclose(
        hi, 1.0, atol=2e-3
    )
    for f in t["frames"]:
        z = np.load(out / f["depth_npy_path"])
        mask = imageio.read_image(out / f["mask_path"])[..., 0] > 0.5
        cam = intrinsics_from_json(t, f, 48, 48, "t")
        pts = unproject_z_depth_opengl(z, np.array(f["transform_matrix"]), cam)
        on_ground = (z > 0) & ~mask
        assert on_ground.sum() > 50  # the floor is seen, has depth, and is not the object
        np.testing.assert_allclose(pts[on_ground][:, 2], -1.0, atol=2e-3)
        np.testing.assert_allclose(np.linalg.norm(pts[mask], axis=-1), 1.0, atol=3e-3)


def test_shutter_moves_the_target_by_the_blur_length():
    spec = CaptureSpec(motion_blur_px=4.0, blurry_views=0.25)
    views = view_captures(spec, 8, seed=0)
    lengths = sorted(v.motion_px for v in views)
    assert lengths == [4.0] * 6 + [32.0] * 2  # a quarter of the views shaken 8x harder
    from pipeline.core.conventions import Pinhole, look_at_opengl

    cam = Pinhole.from_fov_x(128, 128, 40.0)
    pose = look_at_opengl((0, -3.5, 0), (0, 0, 0))
    sub = shutter_poses(pose, views[0], 3.5, cam.fl_x, steps=8)
    np.testing.assert_allclose(sub.mean(0), pose, atol=1e-12)  # centred on the recorded pose
    uv = np.array([project_opengl(np.zeros((1, 3)), q, cam)[0][0] for q in sub])
    span = np.linalg.norm(uv[-1] - uv[0])
    assert span == pytest.approx(
        views[0].motion_px * 7 / 8, rel=1e-6
    )  # sub-frame centres span 7/8 of the shutter


def test_motion_blur_and_defocus_soften_the_image_not_the_truth(tmp_path):
    cfgs = {
        "sharp": CaptureSpec(),
        "moving": CaptureSpec(motion_blur_px=6.0),
        "defocus": CaptureSpec(aperture_radius=0.15, focus_distance=1.5),
    }
    sharpness, depth = {}, {}
    for name, cap in cfgs.items():
        out = tmp_path / name
        synthesize("default", out, RenderConfig(res=64, views=1, spp=32, capture=cap))
        f = load_transforms(out)["frames"][0]
        grey = imageio.read_image(out / f["white_file_path"])[..., :3].mean(-1)
        lap = (
            4 * grey[1:-1, 1:-1]
            - grey[:-2, 1:-1]
            - grey[2:, 1:-1]
            - grey[1:-1, :-2]
            - grey[1:-1, 2:]
        )
        sharpness[name] = float(lap.var())
        depth[name] = np.load(out / f["depth_npy_path"])
    assert (
        sharpness["moving"] < 0.7 * sharpness["sharp"]
        and sharpness["defocus"] < 0.7 * sharpness["sharp"]
    )
    np.testing.assert_array_equal(
        depth["moving"], depth["sharp"]
    )  # the truth is at mid-shutter, lens centre
    np.testing.assert_allclose(
        depth["defocus"], depth["sharp"], rtol=1e-5
    )  # pinhole rays cast, not the lens sensor


def test_capture_scene_is_a_bare_jpg_folder_with_the_truth_apart(tmp_path):
    from pipeline.commands.main import main

    out = tmp_path / "phone"
    assert main(synth_argv("capture", out, res=48, views=8, spp=4)) == 0
    jpgs = sorted(p.name for p in (out / "images").iterdir())
    assert jpgs == [f"r_{i:03d}.jpg" for i in range(8)]
    assert not (out / "transforms.json").exists() and not (out / "meta.json").exists()
    meta = json.loads((out / "truth" / "meta.json").read_text())
    spec = meta["capture"]["spec"]
    assert spec["exposure_stops"] > 0 and spec["distortion"][0] < 0 and spec["motion_blur_px"] > 0
    assert load_transforms(out / "truth")["camera_model"] == "OPENCV"
    clean = tmp_path / "clean"
    flags = ["--clean", "--noise-read", "0.01", "--layout", "nerflab"]
    assert main(synth_argv("capture", clean, *flags, res=48, views=8, spp=4)) == 0
    spec = json.loads((clean / "meta.json").read_text())["capture"]["spec"]
    assert (
        spec["exposure_stops"] == 0
        and spec["distortion"] == [0, 0, 0, 0]
        and spec["noise_read"] == 0.01
    )
