"""Output names: views ``a/r.png`` and ``b/r.png`` render and evaluate to files of their own, every
name stays inside ``--out`` (no separator, no ``..``), and the pose stage gives undistorted images
and masks names of their own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nerf import config as C
from nerf.export.images import RENDER_SUFFIXES, render_run, view_stems
from nerf.trainer import train
from pipeline.core.conventions import Pinhole
from pipeline.core.distortion import Distortion
from pipeline.eval.evaluation import run_eval
from pipeline.eval.geometry import GeometryConfig
from pipeline.pose.inputs import Frame
from pipeline.pose.output import copy_views, output_names
from tests.helpers import tiny_mlp
from tests.reliability.test_dataset_paths import write_dataset, write_image

TINY = C.replace(
    tiny_mlp(depth=2, width=16, color_width=8, pos_freqs=2, samples=4),
    train={"iters": 1, "batch_rays": 32, "ckpt_every": 0},
    data={"downscale": 1},
)
TEST_VIEWS = ["a/r.png", "b/r.png", "c/s.png"]


@pytest.fixture(scope="module")
def colliding_run(tmp_path_factory):
    """A 1-step run on a dataset whose test views ``a/r.png`` and ``b/r.png`` share a stem."""
    root = tmp_path_factory.mktemp("names")
    data = write_dataset(
        root / "ds", {"train": ["t/r.png", "t/q.png", "t/p.png"], "val": [], "test": TEST_VIEWS}
    )
    train(TINY, data, root / "run")
    return root / "run"


def test_render_writes_a_file_per_view_when_stems_repeat(colliding_run, tmp_path):
    out = tmp_path / "render"
    info = render_run(colliding_run, out)
    names = [f["name"] for f in info["frames"]]
    assert names == ["a_r", "b_r", "s"]
    assert [f["file_path"] for f in info["frames"]] == TEST_VIEWS
    assert json.loads((out / "render.json").read_text())["frames"][1]["name"] == "b_r"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["render.json"] + [n + x for n in names for x in RENDER_SUFFIXES]
    )


def test_eval_writes_a_view_image_per_view_when_stems_repeat(colliding_run, tmp_path):
    out = tmp_path / "eval"
    m = run_eval(colliding_run, out, geometry=GeometryConfig(resolution=0), videos=None)
    images = [row["image"] for row in m["views"]]
    assert images == ["views/a_r.png", "views/b_r.png", "views/s.png"]
    assert sorted(p.name for p in (out / "views").iterdir()) == ["a_r.png", "b_r.png", "s.png"]


@pytest.mark.parametrize(
    "names",
    [
        ["../../etc/r.png", "/abs/r.png", "a/./r.png"],
        ["..", ".", "", "/"],
        ["..png", "...", "a/..", "r", "r"],
        ["r", "r_opacity", "r_depth"],
    ],
)
def test_view_stems_are_unique_single_names(names):
    stems = view_stems(names, RENDER_SUFFIXES)
    files = [s + x for s in stems for x in RENDER_SUFFIXES]
    assert len(set(files)) == len(files), stems
    for s in stems:
        assert "/" not in s and s not in ("", ".", ".."), stems
        assert Path("/out", s + ".png").parent == Path("/out")


def _frame(root: Path, image_rel: str, mask: str | None = None) -> Frame:
    src = root / image_rel
    write_image(src, len(image_rel))
    if mask is not None:
        write_image(root / mask, 7)
    return Frame(src.name, src, image_rel, src, root / mask if mask else None, None, "train")


def test_pose_undistorted_images_and_masks_get_names_of_their_own(tmp_path):
    src = tmp_path / "in"
    frames = [
        _frame(src, "images/r.png", "m1/mask.png"),
        _frame(src, "images/r.jpg", "m2/mask.png"),
    ]
    lens = Pinhole(20.0, 20.0, 8.0, 8.0, 16, 16, Distortion(k1=0.01))
    cams = {"r.png": lens, "r.jpg": lens}
    out = tmp_path / "out"
    entries = copy_views(out, frames, np.stack([np.eye(4)] * 2), cams)
    assert [e["file_path"] for e in entries] == ["images/r.png", "images/r.jpg.png"]
    assert [e["mask_path"] for e in entries] == ["masks/mask.png", "masks/mask-2.png"]
    assert all((out / e["file_path"]).is_file() for e in entries)


def test_pose_output_names_stay_clear_of_the_stages_own_files(tmp_path):
    frames = [_frame(tmp_path, "colmap/r.png"), _frame(tmp_path, "transforms.json.png")]
    assert output_names(frames, {}) == ["images/colmap/r.png", "transforms.json.png"]


def test_pose_never_copies_a_view_out_of_its_output(tmp_path):
    frames = [_frame(tmp_path / "in", "a.png")]
    frames[0].image_rel = "../../escape.png"
    out = tmp_path / "deep" / "out"
    entries = copy_views(out, frames, np.eye(4)[None])
    assert entries[0]["file_path"] == "images/escape.png" and (out / "images/escape.png").is_file()
    assert not (tmp_path / "escape.png").exists()


def test_render_refuses_a_dataset_outside_itself_unless_allowed(colliding_run, tmp_path, capsys):
    from pipeline.commands.main import main
    from tests.reliability.test_dataset_paths import outside_dataset

    data, _ = outside_dataset(tmp_path, "absolute")
    out = tmp_path / "render"
    argv = ["render", str(colliding_run), "--data", str(data), "--out", str(out), "-q"]
    assert main([*argv, "--split", "train"]) == 2
    err = capsys.readouterr().err
    assert "nerflab render: error: " in err and "frame 1 (" in err and "Traceback" not in err
    assert "nerflab render: --allow-outside-root reads them anyway" in err
    assert not out.exists() and not any(p.name.startswith(".render") for p in tmp_path.iterdir())
    assert main([*argv, "--split", "train", "--allow-outside-root"]) == 0
    assert (out / "outside.png").is_file()


def test_eval_refuses_a_dataset_outside_itself_unless_allowed(colliding_run, tmp_path, capsys):
    from pipeline.commands.main import main
    from tests.reliability.test_dataset_paths import outside_dataset

    data, _ = outside_dataset(tmp_path, "dotdot")
    out = tmp_path / "eval"
    argv = ["eval", str(colliding_run), "--data", str(data), "--out", str(out), "--force"]
    argv += ["--no-videos", "--geometry-resolution", "0"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "frame 1 (../outside.png): file_path '../outside.png' lies outside" in err
    assert "nerflab eval: --allow-outside-root reads them anyway" in err and not out.exists()
    assert main([*argv, "--allow-outside-root"]) == 0
    assert json.loads((out / "metrics.json").read_text())["views"][0]["name"] == "images/r2.png"
