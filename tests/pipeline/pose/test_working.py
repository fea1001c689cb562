"""The images COLMAP reads: upright copies, one folder, cameras grouped by size and EXIF camera."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pipeline.core.imageio import read_image, read_image_header
from pipeline.pose.colmap import _extraction_groups, _start_params
from pipeline.pose.working import camera_groups, working_folder

PIXELS = (np.arange(40 * 30 * 3).reshape(30, 40, 3) % 251).astype(np.uint8)  # 40 wide, 30 high


def _photo(path, orientation=1, model="Cam", focal35=None, pixels=PIXELS):
    exif = Image.Exif()
    exif[0x0112], exif[0x010F], exif[0x0110] = orientation, "Maker", model
    if focal35:
        exif.get_ifd(0x8769).update({0x920A: 4.0, 0xA405: focal35})
    Image.fromarray(pixels).save(path, exif=exif)
    return path


def test_portrait_and_landscape_are_two_cameras(tmp_path):
    names = {f"v{k}.png": _photo(tmp_path / f"v{k}.png", 6 if k % 3 == 0 else 1) for k in range(6)}
    heads = {n: read_image_header(p) for n, p in names.items()}
    groups = camera_groups(heads)
    assert [len(g.names) for g in groups] == [4, 2]  # largest first
    assert (groups[0].width, groups[0].height) == (40, 30)
    assert (groups[1].width, groups[1].height) == (30, 40)  # orientation 6 turns it upright
    assert set(groups[1].names) == {"v0.png", "v3.png"}


def test_other_camera_models_are_other_cameras_and_exif_focal_starts_them(tmp_path):
    a = _photo(tmp_path / "a.png", model="A", focal35=28)
    b = _photo(tmp_path / "b.png", model="B")
    groups = camera_groups({p.name: read_image_header(p) for p in (a, b)})
    assert len(groups) == 2
    by = {g.model: g for g in groups}
    assert by["A"].focal_px == pytest.approx(28 / 43.2666 * 50, rel=1e-4)  # 50 px diagonal
    assert by["B"].focal_px is None and by["B"].record()["start_focal_from"] == "colmap guess"
    assert _start_params(by["A"], "SIMPLE_PINHOLE") == pytest.approx((32.36, 20.0, 15.0), 1e-3)
    assert _start_params(by["B"], "SIMPLE_PINHOLE") is None


def test_extraction_groups_keep_known_intrinsics_shared(tmp_path):
    from pipeline.pose.colmap import CameraSpec

    a = _photo(tmp_path / "a.png", model="A", focal35=28)
    b = _photo(tmp_path / "b.png", model="B")
    groups = tuple(camera_groups({p.name: read_image_header(p) for p in (a, b)}))
    known = CameraSpec("PINHOLE", (30.0, 30.0, 20.0, 15.0), refine_focal=False)
    assert _extraction_groups(["a.png", "b.png"], groups, known) == [
        (("a.png", "b.png"), known.params)
    ]
    estimated = _extraction_groups(["a.png", "b.png"], groups, CameraSpec("SIMPLE_PINHOLE"))
    assert sorted(n for names, _ in estimated for n in names) == ["a.png", "b.png"]


def test_upright_views_are_read_where_they_lie(tmp_path):
    src = {p.name: p for p in (_photo(tmp_path / f"u{k}.png") for k in range(3))}
    folder, copies = working_folder(
        src, {n: read_image_header(p) for n, p in src.items()}, tmp_path / "w"
    )
    assert folder == tmp_path and copies == {} and not (tmp_path / "w").exists()


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_rotated_views_get_an_upright_copy_in_one_folder(tmp_path, ext):
    (tmp_path / "in").mkdir()
    src = {
        f"r{ext}": _photo(tmp_path / "in" / f"r{ext}", 6),
        f"u{ext}": _photo(tmp_path / "in" / f"u{ext}", 1),
    }
    heads = {n: read_image_header(p) for n, p in src.items()}
    folder, copies = working_folder(src, heads, tmp_path / "w")
    assert folder == tmp_path / "w" and set(copies) == {f"r{ext}"}
    assert sorted(p.name for p in folder.iterdir()) == sorted(src)
    head = read_image_header(copies[f"r{ext}"])
    assert head.orientation == 1 and (head.width, head.height) == (30, 40)
    tol = 0 if ext == ".png" else 0.06  # JPEG at quality 95, no chroma subsampling
    np.testing.assert_allclose(read_image(copies[f"r{ext}"]), read_image(src[f"r{ext}"]), atol=tol)


def _component(cameras: dict[str, dict]):
    from pipeline.pose.colmap import Component

    main = next(iter(cameras.values()))
    poses = {n: np.eye(4) for n in cameras}
    empty = np.zeros((0, 3))
    return Component(poses, empty, np.zeros(0), np.zeros(0, int), 0.5, main, rec=object(),
                     cameras=cameras)  # fmt: skip


def test_cameras_of_a_single_view_keep_the_pinhole(tmp_path):
    from pipeline.pose.colmap import CameraSpec, SfmResult
    from pipeline.pose.config import PoseConfig
    from pipeline.pose.inputs import PoseInput
    from pipeline.pose.stage import choose_camera_model

    cams = {
        f"v{k}.jpg": {"model": "SIMPLE_PINHOLE", "params": [500.0 + k, 200, 150],
                      "width": 400, "height": 300}
        for k in range(3)
    }  # fmt: skip
    result = SfmResult([_component(cams)])
    inp = PoseInput(tmp_path, [], None, {}, None)
    comps, spec, choice = choose_camera_model(
        result, inp, PoseConfig(), CameraSpec("SIMPLE_PINHOLE")
    )
    assert comps is result.components and spec.model == "SIMPLE_PINHOLE"
    assert "a camera with 1 registered view(s)" in choice["reason"]


def test_a_lens_that_folds_over_its_image_is_named():
    from pipeline.pose.stage import _folding_camera

    fine = {"model": "RADIAL", "params": [300.0, 200, 150, -0.05, 0.0], "width": 400, "height": 300}
    folds = {**fine, "params": [300.0, 200, 150, 0.06, -1.7]}
    assert _folding_camera(_component({"a": fine, "b": fine})) is None
    assert "not one to one" in _folding_camera(_component({"a": fine, "b": folds}))
