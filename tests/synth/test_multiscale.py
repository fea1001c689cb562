"""The multi-scale benchmark: every view rendered at 1, 1/2, 1/4, 1/8 with the same camera (sizes,
intrinsics, lossmult, anti-aliased truth), the near and far spheres, the dolly, the Blender layout
with mip-NeRF's metadata.json, the fingerprint and refusals, and the flicker metric's closed
forms."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.core import imageio
from pipeline.core.metrics import MetricError, flicker
from synth.artefacts import CaptureSpec
from synth.dataset import RenderConfig, prepare, render_memory_bytes, synthesize
from synth.layouts import METADATA_KEYS, write_blender_layout
from synth.multiscale import DOLLY_FRAMES, DOLLY_FROM, DOLLY_TO, SCALES, level_name
from synth.rig import dolly_poses, two_orbit_poses
from synth.scene import CameraSpec, MaterialSpec, SceneError, get_scene, load_scene_file
from tests.helpers import load_transforms, synth_argv

RES, VIEWS = 128, 4  # 1/8 scale: 16 x 16 pixels


@pytest.fixture(scope="module")
def ms(tmp_path_factory):
    """4 views of the textured unit sphere at 128 x 128, 16 spp, every scale, and the dolly."""
    out = tmp_path_factory.mktemp("ms") / "sphere"
    calls = []
    cfg = RenderConfig(res=RES, views=VIEWS, spp=16, seed=0, multiscale=True)
    synthesize("sphere", out, cfg, progress=lambda i, n: calls.append((i, n)))
    return {"root": out, "progress": calls}


@pytest.fixture(scope="module")
def ms_blender(ms, tmp_path_factory):
    out = tmp_path_factory.mktemp("ms") / "blender"
    write_blender_layout(ms["root"], out)
    return out


def _frames_by_file(root) -> dict:
    return {f["file_path"]: f for f in load_transforms(root)["frames"]}


def _linear_premultiplied(path) -> np.ndarray:
    x = imageio.read_image(path)  # sRGB, straight alpha
    a = x[..., 3:4]
    return np.concatenate([imageio.linear_from_srgb(x[..., :3]) * a, a], -1)


def test_every_view_has_a_file_per_scale_of_its_size(ms):
    root = ms["root"]
    for i in range(VIEWS):
        for k, s in enumerate(SCALES):
            name = level_name(f"r_{i:03d}", k)
            assert imageio.read_image(root / "images" / f"{name}.png").shape == (
                RES // s,
                RES // s,
                4,
            )
            assert imageio.read_image(root / "masks" / f"{name}.png").shape[:2] == (
                RES // s,
                RES // s,
            )
            assert np.load(root / "depth" / f"{name}.npy").shape == (RES // s, RES // s)
    assert not (root / "exr" / "r_000_d1.exr").exists()  # the EXR at full scale only


def test_intrinsics_divide_by_the_scale_and_lossmult_is_its_square(ms):
    t = load_transforms(ms["root"])
    frames = _frames_by_file(ms["root"])
    assert len(t["frames"]) == VIEWS * len(SCALES)
    full = frames["images/r_001.png"]
    assert (full["fl_x"], full["cx"], full["w"]) == (t["fl_x"], t["cx"], t["w"])
    for k, s in enumerate(SCALES):
        f = frames[f"images/{level_name('r_001', k)}.png"]
        assert f["scale"] == s and f["lossmult"] == s**2  # every scale weighs the same in the loss
        assert (f["w"], f["h"]) == (RES // s, RES // s)
        for key in ("fl_x", "fl_y", "cx", "cy"):
            assert f[key] == pytest.approx(full[key] / s)
        assert f["transform_matrix"] == full["transform_matrix"]  # the same camera
        assert f["split"] == full["split"]
        assert (ms["root"] / f["mask_path"]).is_file()
        assert (ms["root"] / f["depth_npy_path"]).is_file()
    splits = json.loads((ms["root"] / "meta.json").read_text())["splits"]
    for split, views in splits.items():
        listed = t[f"{split}_filenames"]
        assert sorted(listed) == sorted(n for n, f in frames.items() if f["split"] == split)
        assert len(listed) == len(SCALES) * len(views)  # every scale of the split's views


def test_a_coarse_pixel_is_the_mean_over_its_footprint_not_a_point_sample(ms):
    # the box filter at the coarse film integrates the footprint: in expectation the 8 x 8 box mean
    # of the full image (linear, premultiplied); a decimated full image aliases the texture
    root = ms["root"]
    for i in (0, 2):  # the near views: the sphere covers most pixels
        full = _linear_premultiplied(root / "images" / f"r_{i:03d}.png")
        for k, s in list(enumerate(SCALES))[1:]:
            coarse = _linear_premultiplied(root / "images" / f"{level_name(f'r_{i:03d}', k)}.png")
            box = full.reshape(RES // s, s, RES // s, s, 4).mean((1, 3))
            point = full[::s, ::s]
            err_box, err_point = np.abs(coarse - box).mean(), np.abs(coarse - point).mean()
            assert err_box < 0.04  # path-tracing noise at 16 spp (measured 0.02-0.025)
            if s == 8:
                assert err_box < 0.5 * err_point  # measured 0.025 vs 0.08


def test_views_alternate_between_the_near_and_the_far_sphere(ms):
    frames = _frames_by_file(ms["root"])
    meta = json.loads((ms["root"] / "meta.json").read_text())
    radius = get_scene("sphere").camera.radius
    for i in range(VIEWS):
        eye = np.array(frames[f"images/r_{i:03d}.png"]["transform_matrix"])[:3, 3]
        assert np.linalg.norm(eye) == pytest.approx(radius * (2.0 if i % 2 else 1.0))
    orbits = meta["multiscale"]["orbits"]
    assert orbits["near"] == [0, 2] and orbits["far"] == [1, 3]
    assert orbits["far_radius"] == pytest.approx(2 * orbits["near_radius"])
    assert meta["multiscale"]["scales"] == [1, 2, 4, 8] and meta["config"]["multiscale"] is True


def test_two_orbit_rig_keeps_the_rigs_directions():
    spec = CameraSpec(rig="sphere", radius=3.0, target=(0.5, 0.0, -1.0))
    rig = two_orbit_poses(spec, 5, 2.5)
    rel = rig.poses[:, :3, 3] - np.array(spec.target)
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), [3.0, 7.5, 3.0, 7.5, 3.0])
    assert rig.far.tolist() == [False, True, False, True, False]
    from synth.rig import camera_poses

    one = camera_poses(spec, 5)[:, :3, 3] - np.array(spec.target)
    np.testing.assert_allclose(rel / np.linalg.norm(rel, axis=1)[:, None], one / 3.0, atol=1e-12)
    # every camera looks at the target: its -Z axis points there
    forward = -rig.poses[:, :3, 2]
    np.testing.assert_allclose(forward, -rel / np.linalg.norm(rel, axis=1)[:, None], atol=1e-12)
    with pytest.raises(SceneError, match="far_factor"):
        two_orbit_poses(spec, 4, 1.0)


def test_dolly_poses_move_in_a_straight_line_to_the_target():
    poses = dolly_poses(CameraSpec(radius=2.0), (1.0, 0.0, 0.0), 3, 2.0, 1.0)
    np.testing.assert_allclose(poses[:, :3, 3], [[4, 0, 0], [3, 0, 0], [2, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(-poses[:, :3, 2], np.tile([-1.0, 0.0, 0.0], (3, 1)), atol=1e-12)


def test_the_dolly_is_written_apart_from_the_splits(ms):
    root = ms["root"]
    d = json.loads((root / "transforms_dolly.json").read_text())
    t = load_transforms(root)
    assert d["camera_angle_x"] == pytest.approx(t["camera_angle_x"])
    assert len(d["frames"]) == DOLLY_FRAMES
    view0 = np.array(_frames_by_file(root)["images/r_000.png"]["transform_matrix"])[:3, 3]
    radius = np.linalg.norm(view0)
    distances = []
    for k, f in enumerate(d["frames"]):
        assert set(f) == {"file_path", "transform_matrix", "w", "h", "fl_x", "fl_y", "cx", "cy"}
        assert f["file_path"] == f"./dolly/r_{k:03d}" and (f["w"], f["fl_x"]) == (RES, t["fl_x"])
        assert imageio.read_image(root / "dolly" / f"r_{k:03d}.png").shape == (RES, RES, 4)
        eye = np.array(f["transform_matrix"])[:3, 3]
        np.testing.assert_allclose(eye / np.linalg.norm(eye), view0 / radius, atol=1e-9)
        distances.append(np.linalg.norm(eye))
    np.testing.assert_allclose(distances, np.linspace(DOLLY_FROM, DOLLY_TO, DOLLY_FRAMES) * radius)
    listed = sum((t[f"{s}_filenames"] for s in ("train", "val", "test")), [])
    assert not any("dolly" in n for n in listed + [f["file_path"] for f in t["frames"]])
    meta = json.loads((root / "meta.json").read_text())["multiscale"]["dolly"]
    assert (meta["frames"], meta["from_radius_factor"], meta["to_radius_factor"]) == (24, 2.5, 0.8)
    assert meta["file"] == "transforms_dolly.json"


def test_progress_counts_every_scale_and_the_dolly(ms):
    n = VIEWS * len(SCALES) + DOLLY_FRAMES
    assert ms["progress"] == [(i, n) for i in range(1, n + 1)]


def test_blender_layout_is_mipnerfs_multiscale_blender(ms, ms_blender):
    out = ms_blender
    meta = json.loads((out / "metadata.json").read_text())
    assert set(meta) == {"train", "val", "test"}
    splits = json.loads((ms["root"] / "meta.json").read_text())["splits"]
    for split in ("train", "val", "test"):
        t = json.loads((out / f"transforms_{split}.json").read_text())
        assert t["camera_angle_x"] == pytest.approx(load_transforms(ms["root"])["camera_angle_x"])
        n = len(splits[split])
        assert len(t["frames"]) == n * len(SCALES)
        for j, f in enumerate(t["frames"]):
            view, k = divmod(j, len(SCALES))  # view-major, as mip-NeRF orders them
            assert f["file_path"] == f"./{split}/" + level_name(f"r_{view}", k)
            assert f["scale"] == 2**k and f["lossmult"] == 4**k and f["w"] == RES // 2**k
            assert {"transform_matrix", "h", "fl_x", "fl_y", "cx", "cy"} <= set(f)
            img = imageio.read_image(out / f"{f['file_path']}.png")
            assert img.shape == (RES // 2**k, RES // 2**k, 4)
        m = meta[split]
        assert tuple(m) == METADATA_KEYS
        assert all(len(v) == n * len(SCALES) for v in m.values())
        assert m["label"] == [k for _ in range(n) for k in range(len(SCALES))]
        assert m["lossmult"] == [4**k for k in m["label"]]
        assert m["width"] == [RES // 2**k for k in m["label"]]
        assert all((out / p).is_file() for p in m["file_path"])
        assert all(0 < a < b for a, b in zip(m["near"], m["far"]))
        np.testing.assert_allclose(m["focal"], [f["fl_x"] for f in t["frames"]])
    assert (out / "transforms_dolly.json").is_file() and (out / "dolly" / "r_023.png").is_file()


def test_cli_flag_renders_the_blender_multiscale_layout(tmp_path):
    from pipeline.commands.main import main

    out = tmp_path / "bl"
    argv = synth_argv("sphere", out, "--multiscale", "--layout", "blender", res=16, views=3, spp=2)
    assert main(argv) == 0
    t = json.loads((out / "transforms_train.json").read_text())
    assert [f["w"] for f in t["frames"]] == [16, 8, 4, 2]
    assert (out / "metadata.json").is_file() and (out / "transforms_dolly.json").is_file()


def test_fingerprint_holds_the_multiscale_setting():
    # an untextured sphere: prepare() without making the texture
    scene = dataclasses.replace(get_scene("sphere"), materials={"leaves": MaterialSpec()})
    base = RenderConfig(res=32, views=4)
    plain = prepare(scene, base).fingerprint
    multi = prepare(scene, dataclasses.replace(base, multiscale=True)).fingerprint
    assert plain == prepare(scene, dataclasses.replace(base, multiscale=False)).fingerprint
    assert plain != multi
    camera = dataclasses.replace(scene.camera, multiscale=True)
    from_scene = prepare(dataclasses.replace(scene, camera=camera), base)
    assert from_scene.config.multiscale and from_scene.fingerprint == multi
    farther = dataclasses.replace(scene, camera=dataclasses.replace(camera, far_factor=3.0))
    assert prepare(farther, base).fingerprint != multi
    # without multiscale the far sphere is not rendered, and does not count
    off = dataclasses.replace(farther, camera=dataclasses.replace(farther.camera, multiscale=False))
    assert prepare(off, base).fingerprint == plain


@pytest.mark.parametrize(
    "cfg, match",
    [
        (RenderConfig(res=36, multiscale=True), "divisible by 8"),
        (RenderConfig(res=32, multiscale=True, layout="images"), "nerflab or the blender"),
        (
            RenderConfig(res=32, multiscale=True, capture=CaptureSpec(noise_read=0.01)),
            "clean benchmark",
        ),
    ],
)
def test_multiscale_refusals_come_before_rendering(cfg, match):
    with pytest.raises(SceneError, match=match):
        prepare("sphere", cfg)


def test_scene_file_turns_multiscale_on_and_checks_far_factor(tmp_path):
    text = """
[[meshes]]
shape = "sphere"
material = "m"
[materials.m]
type = "diffuse"
[camera]
multiscale = true
far_factor = {far}
"""
    good = tmp_path / "ms.toml"
    good.write_text(text.format(far=3.0))
    p = prepare(str(good), RenderConfig(res=32, views=4))
    assert p.config.multiscale and p.far.tolist() == [False, True, False, True]
    np.testing.assert_allclose(np.linalg.norm(p.poses[1, :3, 3]), 3.0 * 3.5)
    assert not prepare(str(good), RenderConfig(res=32, views=4, multiscale=False)).config.multiscale
    bad = tmp_path / "bad.toml"
    bad.write_text(text.format(far=1.0))
    with pytest.raises(SceneError, match=r"camera\.far_factor"):
        load_scene_file(bad)
    bad.write_text(text.format(far=2.0).replace("multiscale = true", 'multiscale = "yes"'))
    with pytest.raises(SceneError, match="multiscale"):
        load_scene_file(bad)


def test_render_memory_counts_the_coarser_films():
    plain, multi = RenderConfig(res=128), RenderConfig(res=128, multiscale=True)
    extra = render_memory_bytes(multi) - render_memory_bytes(plain)
    assert extra == 256 * (64**2 + 32**2 + 16**2)


# ----------------------------------------------------------------------------------------------
# The flicker metric: 1/(T-1) sum_t mean |I_{t+1} - I_t|


def test_flicker_of_a_still_sequence_is_zero():
    frame = np.random.default_rng(0).random((4, 5, 3))
    assert flicker([frame] * 6) == 0.0


def test_flicker_of_alternating_black_and_white_is_one():
    zeros, ones = np.zeros((3, 4, 3)), np.ones((3, 4, 3))
    assert flicker([zeros, ones] * 4) == 1.0
    assert flicker([zeros, ones, ones]) == 0.5


def test_flicker_of_a_linear_ramp_is_its_step():
    # I_t = 0.1 t everywhere: every step changes every pixel by 0.1
    frames = np.stack([np.full((2, 2), 0.1 * t) for t in range(5)])
    assert flicker(frames) == pytest.approx(0.1)
    # half the pixels flip 0 -> 1 -> 0: each step changes the mean by 0.5
    half = np.zeros((2, 2))
    half[0] = 1.0
    assert flicker([np.zeros((2, 2)), half, np.zeros((2, 2))]) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "frames", [[np.zeros((2, 2))], [np.zeros((2, 2)), np.zeros((3, 2))], np.zeros((3,))]
)
def test_flicker_refuses_fewer_than_two_frames_or_mixed_shapes(frames):
    with pytest.raises(MetricError, match="flicker"):
        flicker(frames)
