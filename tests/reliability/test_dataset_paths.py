"""Datasets that point outside themselves: an absolute or ``../`` path in transforms.json (image,
mask, depth) or a COLMAP image name is refused, naming the frame, unless the user allows images
outside the dataset root (``DataConfig.allow_outside_root``, ``--allow-outside-root``); the pose
stage refuses such inputs (it keeps each image under its input path) and lists files only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nerf.config import DataConfig
from nerf.data.frame_paths import OutsideRootError, lies_inside
from nerf.data.loader import dataset_identity, load_dataset
from pipeline.commands.main import main
from pipeline.core.colmap_io import ColmapCamera, ColmapImage, ColmapModel
from pipeline.core.conventions import look_at_opengl
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.core.imageio import write_png
from pipeline.pose.config import PoseError
from pipeline.pose.inputs import discover
from tests.helpers import write_colmap_model

SIDE = 16


def look_at(angle: float, radius: float = 3.0) -> np.ndarray:
    """``[4, 4]`` OpenGL world_from_cam on a circle about the origin, looking at it."""
    eye = radius * np.array([np.cos(angle), np.sin(angle), 0.3])
    return look_at_opengl(eye, [0.0, 0.0, 0.0])


def write_image(path: Path, seed: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, np.random.default_rng(seed).random((SIDE, SIDE, 3)))


def write_dataset(root: Path, splits: dict[str, list[str]], images: dict[str, Path] | None = None):
    """A nerflab-layout dataset of ``SIDE`` px views at ``root``: ``splits`` names each split's
    ``file_path`` values; ``images`` where the image of a ``file_path`` lies (default
    ``root / file_path``)."""
    images = images or {}
    names = [n for ns in splits.values() for n in ns]
    frames = []
    for k, n in enumerate(names):
        write_image(images.get(n, root / n), k)
        frames.append({"file_path": n, "transform_matrix": look_at(k * 0.7).tolist()})
    t = {
        "fl_x": 20.0,
        "fl_y": 20.0,
        "cx": SIDE / 2,
        "cy": SIDE / 2,
        "w": SIDE,
        "h": SIDE,
        "aabb": [[-1, -1, -1], [1, 1, 1]],
        "frames": frames,
        **{f"{s}_filenames": ns for s, ns in splits.items()},
    }
    root.mkdir(parents=True, exist_ok=True)
    (root / "transforms.json").write_text(json.dumps(t))
    return root


def outside_dataset(tmp_path: Path, how: str) -> tuple[Path, str]:
    """A dataset whose second training frame names ``outside.png`` beside the dataset."""
    outside = tmp_path / "outside.png"
    name = {"dotdot": "../outside.png", "absolute": str(outside), "hidden": "a/../../outside.png"}
    n = name[how]
    root = write_dataset(
        tmp_path / "ds",
        {"train": ["images/r0.png", n], "val": [], "test": ["images/r2.png"]},
        {n: outside},
    )
    return root, n


@pytest.mark.parametrize("how", ["dotdot", "absolute", "hidden"])
def test_a_file_path_outside_the_dataset_is_refused_naming_the_frame(tmp_path, how):
    root, name = outside_dataset(tmp_path, how)
    with pytest.raises(OutsideRootError) as e:
        load_dataset(root, DataConfig(downscale=1))
    msg = str(e.value)
    assert f"{root / 'transforms.json'}: frame 1 ({name}): file_path {name!r}" in msg
    assert "lies outside the dataset's root" in msg
    assert "allow images outside the dataset root" in msg and "--" not in msg
    with pytest.raises(OutsideRootError):  # eval's lineage check reads the same frames
        dataset_identity(root, DataConfig(downscale=1))


def test_allowing_images_outside_the_root_reads_them(tmp_path):
    root, _ = outside_dataset(tmp_path, "dotdot")
    data = load_dataset(root, DataConfig(downscale=1, allow_outside_root=True))
    assert data.splits["train"].names == ["images/r0.png", "../outside.png"]


@pytest.mark.parametrize("key", ["mask_path", "depth_npy_path"])
def test_a_mask_or_depth_outside_the_dataset_is_refused(tmp_path, key):
    root = write_dataset(tmp_path / "ds", {"train": ["r0.png", "r1.png"], "val": [], "test": []})
    t = json.loads((root / "transforms.json").read_text())
    t["frames"][1][key] = "../elsewhere/x.png"
    (root / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(OutsideRootError, match=rf"frame 1 \(r1.png\): {key} '../elsewhere/x.png'"):
        load_dataset(root, DataConfig(downscale=1))


def test_a_colmap_image_name_outside_the_images_folder_is_refused(tmp_path):
    root = tmp_path / "colmap"
    for k, n in enumerate(["a.png", "b.png"]):
        write_image(root / "images" / n, k)
    write_image(tmp_path / "secret.png", 9)
    cam = ColmapCamera(1, "PINHOLE", SIDE, SIDE, (20.0, 20.0, SIDE / 2, SIDE / 2))
    names = ["a.png", "b.png", "../../secret.png"]
    images = {
        k + 1: ColmapImage(k + 1, np.array([1.0, 0, 0, 0]), np.array([0, 0, 3.0 + k]), 1, n)
        for k, n in enumerate(names)
    }
    model = ColmapModel({1: cam}, images, np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    write_colmap_model(model, root / "sparse" / "0")
    with pytest.raises(OutsideRootError) as e:
        load_dataset(root, DataConfig(downscale=1))
    assert "images.bin: image ../../secret.png: image name '../../secret.png' lies outside" in str(
        e.value
    )
    assert str(root / "images") in str(e.value)


def test_the_colmap_layouts_images_beside_the_model_are_inside(tmp_path):
    """``DIR/sparse/0`` given as the dataset, images in ``DIR/images``: the root is that folder."""
    root = tmp_path / "colmap"
    for k, n in enumerate(["a.png", "b.png"]):
        write_image(root / "images" / n, k)
    cam = ColmapCamera(1, "PINHOLE", SIDE, SIDE, (20.0, 20.0, SIDE / 2, SIDE / 2))
    images = {
        k + 1: ColmapImage(k + 1, np.array([1.0, 0, 0, 0]), np.array([0.1 * k, 0, 3.0]), 1, n)
        for k, n in enumerate(["a.png", "b.png"])
    }
    model = ColmapModel({1: cam}, images, np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    write_colmap_model(model, root / "sparse" / "0")
    data = load_dataset(root / "sparse" / "0", DataConfig(downscale=1), splits=("train",))
    assert len(data.splits["train"]) == 2


def test_train_refuses_it_naming_the_flag_and_writes_nothing(tmp_path, capsys):
    root, _ = outside_dataset(tmp_path, "dotdot")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    run = tmp_path / "run"
    argv = ["train", str(root), "--out", str(run), "--preset", "paper-small", "-q"]
    assert main([*argv, "--iters", "1", "--batch-rays", "16", "--downscale", "1"]) == 2
    err = capsys.readouterr().err
    assert "nerflab train: error: " in err and "frame 1 (../outside.png)" in err
    assert "--allow-outside-root reads them anyway" in err and "Traceback" not in err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_the_train_flag_is_kept_in_the_runs_config(tmp_path):
    from pipeline.commands.main import build_parser
    from pipeline.commands.train import config_from_args

    parser = build_parser()
    a = parser.parse_args(["train", "d", "--out", str(tmp_path / "r"), "--allow-outside-root"])
    assert config_from_args(a).data.allow_outside_root is True
    a = parser.parse_args(["train", "d", "--out", str(tmp_path / "r")])
    assert config_from_args(a).data.allow_outside_root is False


def test_lies_inside_is_lexical():
    assert lies_inside("/d", "images/r.png") and lies_inside("/d", "./a/../r.png")
    assert not lies_inside("/d", "../r.png") and not lies_inside("/d", "/d2/r.png")


@pytest.mark.parametrize("key", ["file_path", "mask_path", "white_file_path"])
def test_pose_refuses_inputs_outside_its_directory(tmp_path, key):
    root = write_dataset(tmp_path / "ds", {"train": ["images/a.png", "images/b.png"]})
    write_image(tmp_path / "x.png", 5)
    t = json.loads((root / "transforms.json").read_text())
    t["frames"][1][key] = "../x.png"
    (root / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(PoseError, match=rf"frame 1 \(.*\): {key} '../x.png' lies outside"):
        discover(root)


def test_pose_cli_refusal_writes_nothing(tmp_path, capsys):
    root = write_dataset(tmp_path / "ds", {"train": ["../b/a.png", "../b/b.png"]})
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(["pose", str(root), "--out", str(tmp_path / "posed")]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert "frame 0 (../b/a.png): file_path '../b/a.png' lies outside the input directory" in err
    assert "Traceback" not in err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_pose_keeps_normalised_paths_inside(tmp_path):
    root = write_dataset(tmp_path / "ds", {"train": ["./images/../images/a.png", "images/b.png"]})
    frames, _, _ = discover(root)
    assert [f.image_rel for f in frames] == ["images/a.png", "images/b.png"]


def test_pose_takes_files_only_from_an_image_folder(tmp_path):
    for k, n in enumerate(["a.png", "b.png"]):
        write_image(tmp_path / "imgs" / "images" / n, k)
    (tmp_path / "imgs" / "images" / "sub.png").mkdir()
    frames, _, _ = discover(tmp_path / "imgs")
    assert [f.name for f in frames] == ["a.png", "b.png"]
