"""The pose stage end to end on code-made datasets, and its bad-input cases."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nerf.data.loader import load_dataset
from pipeline.core import imageio
from pipeline.core.conventions import Pinhole, look_at_opengl
from pipeline.core.errors import NerflabError
from pipeline.core.sim3 import Sim3
from pipeline.pose import PoseConfig, PoseError, apply_normalisation, normalisation, run_pose
from pipeline.pose.colmap import Component, SfmResult
from pipeline.pose.inputs import Frame, PoseInput, discover
from pipeline.pose.stage import main_component, pinhole_from_colmap_camera
from synth.dataset import RenderConfig, synthesize
from tests.helpers import random_rotation


@pytest.mark.slow  # a real COLMAP run: make test-slow
def test_textured_scene_registers_every_view_accurately(sfm_default, tmp_path):
    out = tmp_path / "pose"
    report = run_pose(sfm_default, out, PoseConfig(mapper="global"))
    assert report["n_registered"] == report["n_views"] == 32
    s = report["truth"]["summary"]
    assert s["rotation_error_deg"]["mean"] < 1.0
    assert s["correct_rate"] > 0.9
    # The confidence check may distrust one right view (seen on 2026-12-22's machine, at 14ee624
    # and after: r_005); every other registered view is delivered.
    dropped = {Path(n).name for n in report["dropped_distrusted"]}
    assert len(dropped) <= 1, dropped
    t = json.loads((out / "transforms.json").read_text())
    assert len(t["frames"]) == report["n_delivered"] == 32 - len(dropped)
    assert t["applied_scale"] > 0 and len(t["applied_transform"]) == 3
    for sub in (
        "colmap/sparse/0/cameras.bin",
        "colmap/sparse/0/text/images.txt",
        "colmap/sparse/0/points3D.ply",
        "pose_report.json",
        "meta.json",
    ):
        assert (out / sub).exists(), sub
    # The nerf stage reads it unchanged: same split lists (registered views),
    # a box around the object.
    src = json.loads((sfm_default / "transforms.json").read_text())
    d = load_dataset(out)
    assert [len(d.splits[s]) for s in ("train", "val", "test")] == [
        len([n for n in src[f"{s}_filenames"] if Path(n).name not in dropped])
        for s in ("train", "val", "test")
    ]
    # The stored Sim(3) maps the recovered cameras onto the true ones.
    sim = Sim3.from_dict(report["truth"]["sim3_true_from_recon"])
    true = {f["file_path"]: np.array(f["transform_matrix"]) for f in src["frames"]}
    for f in t["frames"]:
        mapped = sim.apply_pose(np.array(f["transform_matrix"])[None])[0]
        assert np.linalg.norm(mapped[:3, 3] - true[f["file_path"]][:3, 3]) < 0.1


@pytest.mark.slow  # a real COLMAP run: make test-slow
def test_untextured_scene_fails_clearly_and_writes_nothing(tmp_path):
    ds = tmp_path / "untextured"
    synthesize("untextured", ds, RenderConfig(res=128, views=16, spp=8))
    out = tmp_path / "pose"
    # No texture, no features: not one image pair verifies, so nothing registers (not a split or a
    # sparse model); the message says so, names the mapper and says what helps.
    with pytest.raises(
        PoseError,
        match=r"COLMAP registered no views \(incremental mapper, 0 verified image pairs\); "
        r"what usually helps: more texture",
    ):
        run_pose(ds, out, PoseConfig(mapper="incremental"))
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pose")]


def test_bad_inputs(tmp_path, tiny_sphere):
    (tmp_path / "empty").mkdir()
    with pytest.raises(PoseError, match="no images"):
        run_pose(tmp_path / "empty", tmp_path / "o1", PoseConfig(intrinsics="estimate"))
    single = tmp_path / "single"
    single.mkdir()
    shutil.copy(tiny_sphere / "images" / "r_000.png", single / "a.png")
    with pytest.raises(PoseError, match="single image"):
        run_pose(single, tmp_path / "o2", PoseConfig(intrinsics="estimate"))
    broken = tmp_path / "broken"
    broken.mkdir()
    shutil.copy(tiny_sphere / "images" / "r_000.png", broken / "a.png")
    (broken / "b.png").write_bytes(b"not a png")
    with pytest.raises(PoseError, match="b.png: unreadable image"):
        run_pose(broken, tmp_path / "o3", PoseConfig(intrinsics="estimate"))
    sizes = tmp_path / "sizes"
    shutil.copytree(tiny_sphere, sizes)
    t = json.loads((sizes / "transforms.json").read_text())
    first = sizes / t["frames"][0]["white_file_path"]
    imageio.write_png(first, np.zeros((20, 24, 3)))
    with pytest.raises(PoseError, match="different sizes"):
        run_pose(sizes, tmp_path / "o4", PoseConfig(intrinsics="known"))
    two = tmp_path / "two"
    two.mkdir()
    for n in ("a.png", "b.png"):
        shutil.copy(tiny_sphere / "images" / "r_000.png", two / n)
    with pytest.raises(PoseError, match="known intrinsics need a transforms.json"):
        run_pose(two, tmp_path / "o5", PoseConfig(intrinsics="known"))
    for o in ("o1", "o2", "o3", "o4", "o5"):
        assert not (tmp_path / o).exists()


def test_normalisation_puts_up_on_z_and_cameras_in_unit_ball():
    rng = np.random.default_rng(0)
    r = random_rotation(rng)
    centre = np.array([3.0, -2.0, 5.0])
    poses = []
    for k in range(12):
        eye = np.array([np.cos(k), np.sin(k), 0.4]) * 7
        poses.append(look_at_opengl(eye, np.zeros(3)))
    poses = np.stack(poses)
    moved = poses.copy()
    moved[:, :3, :3] = r @ poses[:, :3, :3]
    moved[:, :3, 3] = poses[:, :3, 3] @ r.T + centre
    transform, scale = normalisation(moved)
    out = apply_normalisation(moved, transform, scale)
    assert np.linalg.norm(out[:, :3, 3], axis=1).max() == pytest.approx(1.0)
    np.testing.assert_allclose(
        out[:, :3, 1].mean(0) / np.linalg.norm(out[:, :3, 1].mean(0)), [0, 0, 1], atol=1e-9
    )
    # The normalisation is a similarity: distances between cameras keep their ratios.
    d_in = np.linalg.norm(moved[:, None, :3, 3] - moved[None, :, :3, 3], axis=-1)
    d_out = np.linalg.norm(out[:, None, :3, 3] - out[None, :, :3, 3], axis=-1)
    np.testing.assert_allclose(d_out, d_in * scale, atol=1e-12)


@pytest.mark.slow  # a real COLMAP run: make test-slow
def test_same_seed_same_poses(sfm_default, tmp_path):
    a = run_pose(sfm_default, tmp_path / "a", PoseConfig(mapper="incremental", seed=3))
    b = run_pose(sfm_default, tmp_path / "b", PoseConfig(mapper="incremental", seed=3))
    ta = json.loads((tmp_path / "a" / "transforms.json").read_text())
    tb = json.loads((tmp_path / "b" / "transforms.json").read_text())
    assert [f["transform_matrix"] for f in ta["frames"]] == [
        f["transform_matrix"] for f in tb["frames"]
    ]
    assert a["n_points3D"] == b["n_points3D"]


def _input(n: int) -> PoseInput:
    paths = [Path(f"/data/v{i}.png") for i in range(n)]
    frames = [Frame(p.name, p, f"images/{p.name}", p, None, None, "train") for p in paths]
    return PoseInput(Path("/data"), frames, None, {}, None)


def _component(names) -> Component:
    return Component(
        {n: np.eye(4) for n in names},
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, np.int64),
        0.5,
        {"model": "PINHOLE", "params": [1.0, 1.0, 0.5, 0.5], "width": 1, "height": 1},
    )


@pytest.mark.parametrize(
    "sizes, message",
    [
        ([], r"/data: COLMAP registered no views \(global mapper, 7 verified image pairs\)"),
        ([0, 0], r"COLMAP registered no views"),  # empty components count as none
        ([6, 4], r"split into 2 components \(sizes \[6, 4\]\)"),
        ([8, 3], r"split into 2 components \(sizes \[8, 3\]\)"),
        (
            [8],
            (
                r"only 8 of 10 views registered \(80% < 90%\); "
                r"unregistered: \['v8.png', 'v9.png'\]; what usually helps"
            ),
        ),
    ],
)
def test_main_component_refuses_no_split_or_partial_reconstructions(sizes, message):
    inp = _input(10)
    result = SfmResult([_component(inp.names[:k]) for k in sizes], n_verified_pairs=7)
    with pytest.raises(PoseError, match=message):
        main_component(result, inp, PoseConfig())


def test_main_component_is_the_largest_and_ignores_specks():
    inp = _input(10)
    main, speck = (
        _component(inp.names[:9]),
        _component(inp.names[9:]),
    )  # 2-view specks never count as a split
    assert main_component(SfmResult([main, speck]), inp, PoseConfig()) is main
    assert main_component(
        SfmResult([_component(inp.names[:8])]), inp, PoseConfig(min_registered=0.8)
    ).poses


@pytest.mark.parametrize(
    "model, params, expected",
    [
        ("PINHOLE", [300.0, 310.0, 64.5, 60.5], Pinhole(300.0, 310.0, 64.5, 60.5, 128, 120)),
        ("SIMPLE_PINHOLE", [300.0, 64.5, 60.5], Pinhole(300.0, 300.0, 64.5, 60.5, 128, 120)),
    ],
)
def test_pinhole_from_colmap_camera(model, params, expected):
    assert (
        pinhole_from_colmap_camera({"model": model, "params": params, "width": 128, "height": 120})
        == expected
    )


def test_impossible_known_intrinsics_are_refused_before_colmap(tmp_path):
    data = tmp_path / "zero_focal"
    (data / "images").mkdir(parents=True)
    frames = []
    for i in range(3):
        Image.new("RGB", (16, 16)).save(data / "images" / f"{i}.png")
        frames.append({"file_path": f"images/{i}.png", "transform_matrix": np.eye(4).tolist()})
    (data / "transforms.json").write_text(
        json.dumps({"fl_x": 0.0, "w": 16, "h": 16, "frames": frames})
    )
    with pytest.raises(NerflabError, match="transforms.json: focal lengths must be positive"):
        run_pose(data, tmp_path / "out", PoseConfig(intrinsics="known"))
    assert not (tmp_path / "out").exists()


def test_bare_image_folder_takes_every_eighth_view_as_test(tmp_path):
    (tmp_path / "images").mkdir()
    for i in range(10):
        (tmp_path / "images" / f"{i:02d}.png").write_bytes(b"")
    frames, transforms, _ = discover(tmp_path)
    assert transforms is None
    # the rest all train: a capture spares no view for validation
    assert [f.split for f in frames] == ["test"] + ["train"] * 7 + ["test", "train"]
    for p in sorted((tmp_path / "images").iterdir())[3:]:
        p.unlink()
    assert [f.split for f in discover(tmp_path)[0]] == ["train"] * 3  # a few images all train


def test_box_holds_the_points_the_cameras_surround_not_the_far_ground():
    from pipeline.core.conventions import look_at_opengl
    from pipeline.pose.output import points_near_cameras, robust_aabb

    rng = np.random.default_rng(0)
    poses = np.stack(
        [look_at_opengl((np.cos(a), np.sin(a), 0.3), (0, 0, 0)) for a in np.linspace(0, 6.2, 24)]
    )
    obj = rng.uniform(-0.3, 0.3, (500, 3))  # an object at the focus
    ground = np.c_[
        rng.uniform(-300, 300, (2000, 2)), np.full(2000, -0.3)
    ]  # a ground out to the horizon
    lo, hi = robust_aabb(points_near_cameras(np.r_[obj, ground], poses), 1.0, 0.0)
    assert np.all(hi - lo < 2.1)  # no wider than the cameras' circle (it was ~600 wide)
    assert np.all(lo <= obj.min(0) + 0.05) and np.all(hi >= obj.max(0) - 0.05)
    np.testing.assert_array_equal(
        points_near_cameras(obj, poses), obj
    )  # an object alone keeps every point
