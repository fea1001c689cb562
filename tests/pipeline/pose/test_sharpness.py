"""Blurry-frame rejection (pipeline/pose/sharpness.py)
and its place in the pose stage's input checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.core import imageio
from pipeline.pose import PoseConfig, PoseError
from pipeline.pose.inputs import prepare_input
from pipeline.pose.sharpness import blurry_views, laplacian_variance, neighbour_ratios


def box_blur(img: np.ndarray, n: int) -> np.ndarray:
    """A horizontal ``n``-pixel box blur (camera shake along x), edges clamped."""
    pad = np.pad(img, ((0, 0), (n // 2, n - 1 - n // 2), (0, 0)), mode="edge")
    return np.mean([pad[:, k : k + img.shape[1]] for k in range(n)], axis=0)


def frames(n: int = 7, size: int = 48, seed: int = 0) -> list[np.ndarray]:
    """``n`` views of one random texture, each shifted by 3 pixels: a camera panning over it."""
    tex = np.random.default_rng(seed).uniform(0, 1, (size, size + 3 * n, 3))
    return [tex[:, 3 * i : 3 * i + size] for i in range(n)]


def test_laplacian_variance_closed_forms():
    assert laplacian_variance(np.full((9, 9, 3), 0.3)) == 0.0
    # A one-pixel checkerboard 0.5 +- 0.25: every interior Laplacian is -+8 * 0.25 = -+2,
    # so var = 4.
    i, j = np.meshgrid(np.arange(10), np.arange(12), indexing="ij")
    board = 0.5 + 0.25 * (-1.0) ** (i + j)
    assert laplacian_variance(board) == pytest.approx(4.0)
    assert laplacian_variance(np.repeat(board[..., None], 3, -1)) == pytest.approx(
        4.0
    )  # grey weights sum to 1
    assert laplacian_variance(np.zeros((2, 5))) == 0.0  # no interior pixel


def test_neighbour_ratios_compare_with_the_median_of_two_each_side():
    # view 2 sees [1, 1, 1, 1]; the ends use the neighbours they have:
    # view 0 sees [1, 0.25] -> median 0.625
    assert neighbour_ratios([1.0, 1.0, 0.25, 1.0, 1.0]) == [1.6, 1.0, 0.25, 1.0, 1.6]
    assert neighbour_ratios([1.0, 2.0, 0.25])[0] == pytest.approx(1 / 1.125)
    assert neighbour_ratios([0.0, 0.0]) == [float("inf"), float("inf")]


@pytest.mark.parametrize("blur_px, rejected", [(1, False), (3, True), (7, True)])  # 1: no blur
def test_a_shaken_frame_is_rejected_and_its_sharp_neighbours_kept(blur_px, rejected):
    imgs = frames()
    imgs[3] = box_blur(imgs[3], blur_px)
    names = [f"{i:02d}.png" for i in range(len(imgs))]
    ratio = PoseConfig().blur_min_ratio
    views = blurry_views(names, [laplacian_variance(im) for im in imgs], min_ratio=ratio)
    assert [v["kept"] for v in views] == [True, True, True, not rejected, True, True, True]
    if rejected:
        assert views[3]["reason"].startswith("blurry: sharpness (variance of the Laplacian)")
        assert views[3]["neighbour_ratio"] < ratio


def test_neighbours_are_taken_in_name_order_not_input_order():
    imgs = frames()
    imgs[3] = box_blur(imgs[3], 5)
    names = [f"{i:02d}.png" for i in range(len(imgs))]
    order = [6, 3, 0, 5, 1, 4, 2]
    views = blurry_views(
        [names[i] for i in order], [laplacian_variance(imgs[i]) for i in order], min_ratio=0.55
    )
    assert [v["name"] for v in views if not v["kept"]] == ["03.png"]


def _bare_folder(path, imgs) -> None:
    (path / "images").mkdir(parents=True)
    for i, im in enumerate(imgs):
        imageio.write_png(path / "images" / f"{i:02d}.png", im)


def test_a_bare_folder_drops_a_blurry_frame_before_colmap(tmp_path):
    imgs = frames()
    imgs[2] = box_blur(imgs[2], 5)
    _bare_folder(tmp_path / "shots", imgs)
    inp = prepare_input(tmp_path / "shots", PoseConfig(intrinsics="estimate"))
    assert (
        [r["name"] for r in inp.rejected] == ["02.png"]
        and "02.png" not in inp.names
        and len(inp.names) == 6
    )
    assert [b["kept"] for b in inp.blur] == [True, True, False, True, True, True, True]
    # off when asked, and off by default for a dataset with transforms.json
    assert (
        len(
            prepare_input(
                tmp_path / "shots", PoseConfig(intrinsics="estimate", reject_blurry=False)
            ).names
        )
        == 7
    )
    t = {
        "fl_x": 40.0,
        "w": 48,
        "h": 48,
        "frames": [
            {"file_path": f"images/{i:02d}.png", "transform_matrix": np.eye(4).tolist()}
            for i in range(7)
        ],
    }
    (tmp_path / "shots" / "transforms.json").write_text(json.dumps(t))
    inp = prepare_input(tmp_path / "shots", PoseConfig(intrinsics="estimate"))
    assert len(inp.names) == 7 and inp.blur == [] and inp.rejected == []
    assert [
        r["name"]
        for r in prepare_input(tmp_path / "shots", PoseConfig(reject_blurry=True)).rejected
    ] == ["02.png"]


def test_too_few_sharp_views_is_refused_naming_the_check(tmp_path):
    sharp, shaken = frames(2)
    _bare_folder(
        tmp_path / "shots", [sharp, box_blur(shaken, 9)]
    )  # one sharp view left: nothing to pose
    with pytest.raises(PoseError, match=r"views are blurry .*reject_blurry=False"):
        prepare_input(tmp_path / "shots", PoseConfig(intrinsics="estimate"))
