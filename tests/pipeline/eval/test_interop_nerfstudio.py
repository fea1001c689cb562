"""Our datasets read by nerfstudio's own data parsers (issue 18): depth, round trip, points, splits.

Skipped without nerfstudio. It is an optional tool, not a dependency; install it beside our torch
with ``pip install --no-deps nerfstudio==1.1.5 jaxtyping wadler_lindig rich markdown-it-py mdurl
appdirs requests opencv-python-headless`` (docs/interop.md). Its parsers import a few modules they
never use here (``torch.utils.tensorboard`` wants the tensorboard package, ``newrawpy``, and
``open3d`` for reading the PLY); where those are absent they are stubbed, open3d by a reader of the
binary PLY layout :func:`pipeline.pose.output.write_point_ply` writes.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import sys
import types
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from pipeline.core.colmap_io import read_model
from synth.layouts import write_blender_layout, write_nerfstudio_layout

INSTALL = (
    "pip install --no-deps nerfstudio==1.1.5 jaxtyping wadler_lindig rich "
    "markdown-it-py mdurl appdirs requests opencv-python-headless"
)
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("nerfstudio") is None or importlib.util.find_spec("cv2") is None,
    reason=f"nerfstudio (with cv2) is not installed; optional, install with: {INSTALL}",
)


def _read_ply(path: str):
    """open3d.io.read_point_cloud's stand-in: the binary PLY of write_point_ply (xyz float32,
    rgb uint8)."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    n = int(
        next(
            ln.split()[2]
            for ln in raw[:end].decode().splitlines()
            if ln.startswith("element vertex")
        )
    )
    rec = np.frombuffer(raw[end:], dtype=[("p", "<f4", 3), ("c", "u1", 3)], count=n)
    return types.SimpleNamespace(points=rec["p"].astype(np.float64), colors=rec["c"] / 255.0)


@pytest.fixture(scope="module")
def ns():
    """nerfstudio's parser modules, with stubs for the imports they do not need here."""
    importlib.import_module(
        "cv2"
    )  # imported before the patch, so that leaving it does not drop cv2 (a re-import breaks it)
    missing = {}
    if importlib.util.find_spec("tensorboard") is None:
        missing["torch.utils.tensorboard"] = mock.MagicMock()
    for name in ("newrawpy", "rawpy"):
        if importlib.util.find_spec(name) is None:
            missing[name] = mock.MagicMock()
    if importlib.util.find_spec("open3d") is None:
        missing["open3d"] = types.SimpleNamespace(
            io=types.SimpleNamespace(read_point_cloud=_read_ply)
        )
    with mock.patch.dict(sys.modules, missing):
        mods = types.SimpleNamespace(
            nerfstudio=importlib.import_module("nerfstudio.data.dataparsers.nerfstudio_dataparser"),
            colmap=importlib.import_module("nerfstudio.data.dataparsers.colmap_dataparser"),
            blender=importlib.import_module("nerfstudio.data.dataparsers.blender_dataparser"),
            depth=importlib.import_module("nerfstudio.data.datasets.depth_dataset"),
            base=importlib.import_module("nerfstudio.data.dataparsers.base_dataparser"),
        )
        yield mods


def _names(outputs) -> list[str]:
    return [Path(p).name for p in outputs.image_filenames]


def test_nerfstudio_layout_gives_true_depths_without_flags(ns, tiny_sphere, tmp_path):
    out = tmp_path / "ns"
    write_nerfstudio_layout(tiny_sphere, out)
    parser = ns.nerfstudio.NerfstudioDataParserConfig(
        data=out
    ).setup()  # every option at its default
    outputs = parser.get_dataparser_outputs("train")
    truth = json.loads((tiny_sphere / "transforms.json").read_text())
    assert _names(outputs) == sorted(Path(n).name for n in truth["train_filenames"])
    assert len(outputs.mask_filenames) == len(outputs.image_filenames)
    depth = ns.depth.DepthDataset(outputs)
    errors = []
    for i, name in enumerate(_names(outputs)):
        z_ns = (
            depth.get_metadata({"image_idx": i})["depth_image"][..., 0].numpy()
            / outputs.dataparser_scale
        )
        z_true = np.load(tiny_sphere / "depth" / name.replace(".png", ".npy"))
        surface = z_true > 0
        assert np.array_equal(z_ns > 0, surface)
        errors.append(np.abs(z_ns - z_true)[surface].max())
    print(
        f"nerfstudio depth vs truth: max |error| {max(errors) * 1e3:.3f} mm "
        f"over {len(errors)} views"
    )
    assert max(errors) <= 0.5e-3 + 1e-5  # half a millimetre: the PNG's rounding


def test_nerflab_layout_gives_true_depths_without_flags(ns, tiny_sphere):
    """Our own layout: splits, masks, poses,
    and its depth PNGs read as true depths at nerfstudio's defaults."""
    outputs = (
        ns.nerfstudio.NerfstudioDataParserConfig(data=tiny_sphere)
        .setup()
        .get_dataparser_outputs("test")
    )
    truth = json.loads((tiny_sphere / "transforms.json").read_text())
    assert _names(outputs) == sorted(Path(n).name for n in truth["test_filenames"])
    depth = ns.depth.DepthDataset(outputs)
    for i, name in enumerate(_names(outputs)):
        z_ns = (
            depth.get_metadata({"image_idx": i})["depth_image"][..., 0].numpy()
            / outputs.dataparser_scale
        )
        z_true = np.load(tiny_sphere / "depth" / name.replace(".png", ".npy"))
        np.testing.assert_allclose(z_ns, z_true, atol=0.5e-3 + 1e-5)


def test_blender_layout_reads_with_nerfstudio(ns, tiny_sphere, tmp_path):
    write_blender_layout(tiny_sphere, tmp_path / "bl")
    outputs = (
        ns.blender.BlenderDataParserConfig(data=tmp_path / "bl")
        .setup()
        .get_dataparser_outputs("train")
    )
    truth = json.loads((tiny_sphere / "transforms.json").read_text())
    assert len(outputs.image_filenames) == len(truth["train_filenames"])
    by_path = {f["file_path"]: f for f in truth["frames"]}
    ours = np.array([by_path[n]["transform_matrix"] for n in truth["train_filenames"]])[:, :3]
    np.testing.assert_allclose(
        outputs.cameras.camera_to_worlds.numpy() / [1, 1, 1, outputs.dataparser_scale],
        ours,
        atol=1e-5,
    )


@pytest.fixture(scope="module")
def pose_out(sfm_default, tmp_path_factory):
    from pipeline.pose import PoseConfig, run_pose

    out = tmp_path_factory.mktemp("interop") / "pose"
    run_pose(sfm_default, out, PoseConfig(mapper="global"))
    return out


def _colmap_world_from_cam(pose_out: Path) -> dict[str, np.ndarray]:
    model = read_model(pose_out / "colmap" / "sparse" / "0")
    return {im.name: im.world_from_cam for im in model.images.values()}


@pytest.mark.slow  # a real COLMAP run
def test_pose_dataset_round_trips_to_colmap_exactly(ns, pose_out):
    outputs = (
        ns.nerfstudio.NerfstudioDataParserConfig(data=pose_out)
        .setup()
        .get_dataparser_outputs("train")
    )
    back = outputs.transform_poses_to_original_space(
        outputs.cameras.camera_to_worlds, camera_convention="opencv"
    )
    t = json.loads((pose_out / "transforms.json").read_text())
    colmap_name = {Path(f["file_path"]).name: f["colmap_name"] for f in t["frames"]}
    true = _colmap_world_from_cam(pose_out)
    ref = np.stack([true[colmap_name[n]][:3] for n in _names(outputs)])
    back = back.double().numpy()
    centre_err = np.linalg.norm(back[:, :, 3] - ref[:, :, 3], axis=1)
    spread = np.linalg.norm(ref[:, :, 3] - ref[:, :, 3].mean(0), axis=1).max()
    rot_err = np.abs(back[:, :, :3] - ref[:, :, :3]).max()
    print(
        f"round trip: max centre error {centre_err.max():.2e} COLMAP units "
        f"(camera spread {spread:.3g}), "
        f"max rotation entry error {rot_err:.2e}"
    )
    assert centre_err.max() <= 1e-5 * spread and rot_err <= 1e-5


@pytest.mark.slow  # a real COLMAP run
def test_pose_dataset_points_align_without_a_prompt(ns, pose_out, monkeypatch):
    before = (pose_out / "transforms.json").read_bytes()
    monkeypatch.setattr(
        "rich.prompt.Confirm.ask", lambda *a, **k: pytest.fail("nerfstudio prompted on stdin")
    )
    cfg = ns.nerfstudio.NerfstudioDataParserConfig(data=pose_out, load_3D_points=True)
    outputs = cfg.setup().get_dataparser_outputs("train")
    assert (pose_out / "transforms.json").read_bytes() == before  # not rewritten
    xyz_ns = outputs.metadata["points3D_xyz"].double().numpy()
    model = read_model(pose_out / "colmap" / "sparse" / "0")
    assert len(xyz_ns) == len(model.points)
    t = json.loads((pose_out / "transforms.json").read_text())
    colmap_name = {Path(f["file_path"]).name: f["colmap_name"] for f in t["frames"]}
    c2w_ns = outputs.cameras.camera_to_worlds[0].double().numpy()  # OpenGL, nerfstudio's frame
    fx, fy = float(outputs.cameras.fx[0]), float(outputs.cameras.fy[0])
    cx, cy = float(outputs.cameras.cx[0]), float(outputs.cameras.cy[0])
    p_cam = (xyz_ns - c2w_ns[:, 3]) @ c2w_ns[:, :3]  # OpenGL camera axes
    uv_ns = np.c_[fx * p_cam[:, 0] / -p_cam[:, 2] + cx, fy * -p_cam[:, 1] / -p_cam[:, 2] + cy]
    w2c = np.linalg.inv(_colmap_world_from_cam(pose_out)[colmap_name[_names(outputs)[0]]])
    q = model.points @ w2c[:3, :3].T + w2c[:3, 3]  # OpenCV camera axes, COLMAP's frame
    uv = np.c_[fx * q[:, 0] / q[:, 2] + cx, fy * q[:, 1] / q[:, 2] + cy]
    front = q[:, 2] > 0
    diff = np.linalg.norm(uv_ns - uv, axis=1)[front]
    print(
        f"points: {len(xyz_ns)}; projected into the first view "
        "with nerfstudio's camera vs COLMAP's: "
        f"median {np.median(diff):.2e} px, max {diff.max():.2e} px"
    )
    assert np.median(diff) < 1e-2 and diff.max() < 0.1


@pytest.mark.slow  # a real COLMAP run
def test_pose_dataset_colmap_parser_uses_our_splits(ns, pose_out):
    t = json.loads((pose_out / "transforms.json").read_text())
    for split, ours in (("train", "train"), ("val", "val"), ("test", "test")):
        outputs = (
            ns.colmap.ColmapDataParserConfig(data=pose_out, load_3D_points=False)
            .setup()
            .get_dataparser_outputs(split)
        )
        want = sorted(f["colmap_name"] for f in t["frames"] if f["split"] == ours)
        assert sorted(_names(outputs)) == sorted(Path(n).name for n in want), split
