"""The pose stage end to end on code-made datasets, and its bad-input cases."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.core import imageio
from pipeline.pose import PoseConfig, PoseError, apply_normalisation, normalisation, run_pose


def test_textured_scene_registers_every_view_accurately(sfm_default, tmp_path):
    out = tmp_path / "pose"
    report = run_pose(sfm_default, out, PoseConfig(mapper="global"))
    assert report["n_registered"] == report["n_views"] == 32
    s = report["truth"]["summary"]
    assert s["rotation_error_deg"]["mean"] < 1.0
    assert s["correct_rate"] > 0.9
    t = json.loads((out / "transforms.json").read_text())
    assert len(t["frames"]) == 32 and t["applied_scale"] > 0 and len(t["applied_transform"]) == 3
    for sub in ("colmap/sparse/0/cameras.bin", "colmap/sparse/0/text/images.txt", "colmap/sparse/0/points3D.ply",
                "pose_report.json", "meta.json"):
        assert (out / sub).exists(), sub
    # The nerf stage reads it unchanged: same split lists (registered views), a box around the object.
    from nerf.data import load_dataset

    src = json.loads((sfm_default / "transforms.json").read_text())
    d = load_dataset(out)
    assert [len(d.splits[s]) for s in ("train", "val", "test")] == [len(src[f"{s}_filenames"]) for s in ("train", "val", "test")]
    # The stored Sim(3) maps the recovered cameras onto the true ones.
    from pipeline.core.sim3 import Sim3

    sim = Sim3.from_dict(report["truth"]["sim3_true_from_recon"])
    true = {f["file_path"]: np.array(f["transform_matrix"]) for f in src["frames"]}
    for f in t["frames"]:
        mapped = sim.apply_pose(np.array(f["transform_matrix"])[None])[0]
        assert np.linalg.norm(mapped[:3, 3] - true[f["file_path"]][:3, 3]) < 0.1


def test_untextured_scene_fails_clearly_and_writes_nothing(tmp_path):
    from synth.dataset import RenderConfig, synthesize

    ds = tmp_path / "untextured"
    synthesize("untextured", ds, RenderConfig(res=128, views=16, spp=8))
    out = tmp_path / "pose"
    with pytest.raises(PoseError, match="help") as info:
        run_pose(ds, out, PoseConfig(mapper="incremental"))
    assert "registered" in str(info.value) or "components" in str(info.value) or "points" in str(info.value)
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
    with pytest.raises(PoseError, match="known needs a transforms.json"):
        run_pose(two, tmp_path / "o5", PoseConfig(intrinsics="known"))
    for o in ("o1", "o2", "o3", "o4", "o5"):
        assert not (tmp_path / o).exists()


def test_normalisation_puts_up_on_z_and_cameras_in_unit_ball():
    from pipeline.core.conventions import look_at_opengl
    from tests.helpers import random_rotation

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
    np.testing.assert_allclose(out[:, :3, 1].mean(0) / np.linalg.norm(out[:, :3, 1].mean(0)), [0, 0, 1], atol=1e-9)
    # The normalisation is a similarity: distances between cameras keep their ratios.
    d_in = np.linalg.norm(moved[:, None, :3, 3] - moved[None, :, :3, 3], axis=-1)
    d_out = np.linalg.norm(out[:, None, :3, 3] - out[None, :, :3, 3], axis=-1)
    np.testing.assert_allclose(d_out, d_in * scale, atol=1e-12)


def test_same_seed_same_poses(sfm_default, tmp_path):
    a = run_pose(sfm_default, tmp_path / "a", PoseConfig(mapper="incremental", seed=3))
    b = run_pose(sfm_default, tmp_path / "b", PoseConfig(mapper="incremental", seed=3))
    ta = json.loads((tmp_path / "a" / "transforms.json").read_text())
    tb = json.loads((tmp_path / "b" / "transforms.json").read_text())
    assert [f["transform_matrix"] for f in ta["frames"]] == [f["transform_matrix"] for f in tb["frames"]]
    assert a["n_points3D"] == b["n_points3D"]
