"""Blurry-frame rejection (pipeline/pose/sharpness.py)
and its place in the pose stage's input checks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.core import imageio
from pipeline.pose import PoseConfig, PoseError
from pipeline.pose.inputs import prepare_input
from pipeline.pose.sharpness import (
    BlurScore,
    blur_from_ratio,
    blur_score,
    blurry_views,
    correlate_along,
    gaussian_kernels,
    laplacian_variance,
    neighbour_ratios,
    sharpness_from_blur,
)

CAMERA_PX = 0.5  # the Gaussian blur of the test "camera" (Mitsuba's default pixel filter)
OLD_MIN_RATIO = 0.55  # the variance-of-the-Laplacian filter this module replaced rejected below it


def box_blur(img: np.ndarray, n: int) -> np.ndarray:
    """A horizontal ``n``-pixel box blur (camera shake along x), edges clamped."""
    pad = np.pad(img, ((0, 0), (n // 2, n - 1 - n // 2), (0, 0)), mode="edge")
    return np.mean([pad[:, k : k + img.shape[1]] for k in range(n)], axis=0)


def gaussian_blur(img: np.ndarray, s: float) -> np.ndarray:
    """``[h, w, 3]`` image blurred by a Gaussian of ``s`` pixels (defocus), each channel."""
    k = gaussian_kernels(s)[0]
    return np.stack(
        [correlate_along(correlate_along(img[..., c], k, 0), k, 1) for c in range(3)], -1
    )


def dead_leaves(h: int, w: int, seed: int, r_min: float = 1.5, r_max: float = 16.0) -> np.ndarray:
    """``[h, w, 3]`` grey "dead leaves" (opaque discs, radii ~ r^-3 in [r_min, r_max] pixels,
    later ones on top; the texture our renders use), integrated over each pixel (4 x 4 samples)
    and blurred by the camera's ``CAMERA_PX``."""
    rng, ss = np.random.default_rng(seed), 4
    g = np.full((h * ss, w * ss), 0.5)
    for _ in range(int(3 * h * w / r_min**2)):
        u = rng.uniform()
        r = (r_min**-2 - u * (r_min**-2 - r_max**-2)) ** -0.5
        cy, cx, v = rng.uniform(-r, h + r), rng.uniform(-r, w + r), rng.uniform(0.05, 0.95)
        y0, y1 = max(0, int((cy - r) * ss)), min(h * ss, int((cy + r) * ss) + 1)
        x0, x1 = max(0, int((cx - r) * ss)), min(w * ss, int((cx + r) * ss) + 1)
        y, x = (np.mgrid[y0:y1, x0:x1] + 0.5) / ss  # the disc's box of samples
        box = g[y0:y1, x0:x1]
        box[(y - cy) ** 2 + (x - cx) ** 2 < r * r] = v
    g = g.reshape(h, ss, w, ss).mean((1, 3))
    return gaussian_blur(np.repeat(g[..., None], 3, -1), CAMERA_PX)


def panning(n: int = 7, size: int = 64, seed: int = 0) -> list[np.ndarray]:
    """``n`` views of one dead-leaves texture, each shifted by 3 pixels: a camera panning it."""
    tex = dead_leaves(size, size + 3 * n, seed)
    return [tex[:, 3 * i : 3 * i + size] for i in range(n)]


def step(n: int, blur_px: float, angle: float, contrast: float = 0.8) -> np.ndarray:
    """``[n, n]`` ideal straight step through the centre, normal at ``angle`` radians, blurred by a
    Gaussian of ``blur_px`` (the erf profile, sampled at pixel centres)."""
    y, x = np.mgrid[0:n, 0:n] + 0.5 - n / 2
    d = x * np.cos(angle) + y * np.sin(angle)
    return 0.5 + 0.5 * contrast * np.vectorize(math.erf)(d / (math.sqrt(2) * blur_px))


def verdicts(imgs: list[np.ndarray]) -> list[dict]:
    cfg = PoseConfig()
    names = [f"{i:02d}.png" for i in range(len(imgs))]
    return blurry_views(names, [blur_score(im) for im in imgs], cfg.blur_min_ratio, cfg.blur_min_px)


def old_neighbour_ratio(imgs: list[np.ndarray], i: int) -> float:
    """View ``i``'s score under the filter this module replaced (variance of the Laplacian)."""
    return neighbour_ratios([laplacian_variance(im) for im in imgs])[i]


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


def test_kernels_keep_a_constant_and_return_the_slope_of_a_ramp():
    gauss, deriv = gaussian_kernels(1.4)
    assert len(gauss) == 2 * 5 + 1 and gauss.sum() == pytest.approx(1.0)
    ramp = np.tile(0.01 * np.arange(40.0), (20, 1))  # [20, 40], slope 0.01 per pixel along x
    out = correlate_along(ramp, deriv, 1)
    np.testing.assert_allclose(out[:, 6:-6], 0.01, rtol=1e-12)  # away from the mirrored borders
    np.testing.assert_allclose(correlate_along(ramp, gauss, 0), ramp, rtol=1e-12)


def test_blur_from_ratio_inverts_the_peak_ratio_of_a_blurred_step():
    b = np.array([0.0, 0.5, 1.0, 2.0, 3.0])
    rho2 = (b**2 + 1.4**2) / (b**2 + 0.7**2)  # (1) of the module docstring
    np.testing.assert_allclose(blur_from_ratio(rho2, 0.7, 1.4), b, atol=1e-7)
    assert blur_from_ratio(np.array([1.0, 0.9]), 0.7, 1.4).tolist() == [4.0, 4.0]  # MAX_BLUR_PX
    assert sharpness_from_blur(0.0) == pytest.approx(math.sqrt(12))  # the pixel's box alone
    assert sharpness_from_blur(1.0) == pytest.approx(1 / math.sqrt(1 + 1 / 12))


@pytest.mark.parametrize("blur_px", [1.0, 1.5, 2.0, 3.0])
@pytest.mark.parametrize("angle", [0.0, 0.4, 0.8, 1.2, 2.0])
def test_a_blurred_step_reads_its_blur_at_any_orientation(blur_px, angle):
    s = blur_score(step(64, blur_px, angle))
    assert s.blur_px == pytest.approx(blur_px, rel=0.1)
    assert s.sharpness == pytest.approx(sharpness_from_blur(s.blur_px))


def test_contrast_and_plain_surroundings_leave_the_blur_unchanged():
    edge = step(64, 1.2, 0.3)
    b = blur_score(edge).blur_px
    assert blur_score(0.5 + 0.1 * (edge - 0.5)).blur_px == pytest.approx(b, rel=1e-4)
    # the same edge in a frame 2.5 times as wide: a sixth of the area near it, the rest plain
    assert blur_score(step(160, 1.2, 0.3)).blur_px == pytest.approx(b, rel=0.03)


def test_too_few_edges_cannot_be_judged_and_are_kept():
    flat = blur_score(np.full((32, 32, 3), 0.4))
    assert flat.edges == 0 and math.isnan(flat.blur_px)
    assert math.isnan(blur_score(np.zeros((10, 10))).blur_px)  # nothing inside the margin
    imgs = panning(3)
    scores = [blur_score(imgs[0]), flat, blur_score(imgs[2])]
    views = blurry_views(["a", "b", "c"], scores, min_ratio=0.7, min_blur_px=0.7)
    assert [v["kept"] for v in views] == [True, True, True]
    assert views[1]["blur_px"] is None and views[1]["sharpness"] is None
    json.dumps(views, allow_nan=False)  # pose_report.json stays valid JSON


def test_neighbour_ratios_compare_with_the_median_of_two_each_side():
    # view 2 sees [1, 1, 1, 1]; the ends use the neighbours they have:
    # view 0 sees [1, 0.25] -> median 0.625
    assert neighbour_ratios([1.0, 1.0, 0.25, 1.0, 1.0]) == [1.6, 1.0, 0.25, 1.0, 1.6]
    assert neighbour_ratios([1.0, 2.0, 0.25])[0] == pytest.approx(1 / 1.125)
    assert neighbour_ratios([0.0, 0.0]) == [float("inf"), float("inf")]
    nan = float("nan")
    assert neighbour_ratios([1.0, nan, 2.0])[0] == 0.5  # a view that cannot be judged is skipped
    assert math.isnan(neighbour_ratios([1.0, nan])[0])  # and no neighbour is left


def test_a_sharp_view_of_plain_content_among_textured_neighbours_is_kept():
    imgs = panning()
    # three quarters of the frame a plain surface, the texture beside it at half its contrast
    plain = imgs[3].copy()
    plain[:, :48] = 0.6
    plain[:, 48:] = 0.6 + 0.5 * (plain[:, 48:] - 0.6)
    # a few large discs: edges as sharp as the texture's, hardly any texture
    discs = dead_leaves(64, 64, seed=5, r_min=10.0, r_max=20.0)
    for view in (plain, discs):
        shots = [*imgs[:3], view, *imgs[4:]]
        assert old_neighbour_ratio(shots, 3) < OLD_MIN_RATIO  # the old filter dropped it
        views = verdicts(shots)
        assert all(v["kept"] for v in views)
        # its edges read as sharp as they are: the camera's blur with the pixel's box
        assert views[3]["blur_px"] == pytest.approx(math.hypot(CAMERA_PX, 12**-0.5), abs=0.12)


@pytest.mark.parametrize("sigma", [1.5, 2.0])
def test_a_defocused_copy_of_a_view_is_rejected_and_its_neighbours_kept(sigma):
    imgs = panning()
    imgs[3] = gaussian_blur(imgs[3], sigma)
    views = verdicts(imgs)
    assert [v["kept"] for v in views] == [True, True, True, False, True, True, True]
    assert views[3]["blur_px"] == pytest.approx(math.hypot(sigma, CAMERA_PX), rel=0.2)
    assert views[3]["reason"].startswith("blurry: its edges are blurred by")
    assert views[3]["neighbour_ratio"] < PoseConfig().blur_min_ratio


@pytest.mark.parametrize("blur_px, rejected", [(1, False), (5, True), (9, True)])  # 1: no blur
def test_a_shaken_frame_is_rejected_across_its_motion(blur_px, rejected):
    imgs = panning()
    imgs[3] = box_blur(imgs[3], blur_px)
    views = verdicts(imgs)
    assert [v["kept"] for v in views] == [True, True, True, not rejected, True, True, True]
    if rejected:  # a horizontal shake widens the edges whose normal is horizontal or diagonal
        assert views[3]["orientation_deg"] != 90.0


def test_a_set_soft_throughout_keeps_its_views():
    imgs = [gaussian_blur(im, 1.2) for im in panning()]  # a soft lens: every view alike
    views = verdicts(imgs)
    assert all(v["blur_px"] > PoseConfig().blur_min_px for v in views)  # blurred, every one
    assert all(v["kept"] for v in views)  # but none blurrier than its neighbours


def test_neighbours_are_taken_in_name_order_not_input_order():
    imgs = panning()
    imgs[3] = box_blur(imgs[3], 5)
    names = [f"{i:02d}.png" for i in range(len(imgs))]
    order = [6, 3, 0, 5, 1, 4, 2]
    views = blurry_views(
        [names[i] for i in order],
        [blur_score(imgs[i]) for i in order],
        min_ratio=0.7,
        min_blur_px=0.7,
    )
    assert [v["name"] for v in views if not v["kept"]] == ["03.png"]


def test_both_conditions_are_needed_to_reject():
    sharp, soft = (
        BlurScore(0.3, sharpness_from_blur(0.3), 0.0, 50),
        BlurScore(1.0, sharpness_from_blur(1.0), 0.0, 50),
    )
    names = [f"{i}" for i in range(5)]
    # soft among sharp: blurred (1.0 >= 0.7) and 1.04 / 3.04 of the neighbours' sharpness
    assert [v["kept"] for v in blurry_views(names, [sharp, sharp, soft, sharp, sharp], 0.7, 0.7)][
        2
    ] is False
    # the same view when its own blur is below min_blur_px: kept
    assert blurry_views(names, [sharp, sharp, soft, sharp, sharp], 0.7, 1.1)[2]["kept"]
    # soft among soft: its ratio is 1
    assert all(v["kept"] for v in blurry_views(names, [soft] * 5, 0.7, 0.7))


def _bare_folder(path, imgs) -> None:
    (path / "images").mkdir(parents=True)
    for i, im in enumerate(imgs):
        imageio.write_png(path / "images" / f"{i:02d}.png", im)


def test_a_bare_folder_drops_a_blurry_frame_before_colmap(tmp_path):
    imgs = panning()
    imgs[2] = box_blur(imgs[2], 5)
    _bare_folder(tmp_path / "shots", imgs)
    inp = prepare_input(tmp_path / "shots", PoseConfig(intrinsics="estimate"))
    assert (
        [r["name"] for r in inp.rejected] == ["02.png"]
        and "02.png" not in inp.names
        and len(inp.names) == 6
    )
    assert [b["kept"] for b in inp.blur] == [True, True, False, True, True, True, True]
    assert {"name", "sharpness", "neighbour_ratio", "kept", "reason", "blur_px"} <= set(inp.blur[0])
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
        "w": 64,
        "h": 64,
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
    sharp, shaken = panning(2)
    _bare_folder(
        tmp_path / "shots", [sharp, box_blur(shaken, 9)]
    )  # one sharp view left: nothing to pose
    with pytest.raises(PoseError, match=r"views are blurry .*reject_blurry=False"):
        prepare_input(tmp_path / "shots", PoseConfig(intrinsics="estimate"))


@pytest.mark.slow  # a 16-view render with motion blur (~7 s alone, more on a shared CPU)
def test_rendered_shaken_views_are_the_ones_rejected(tmp_path):
    from synth.artefacts import CaptureSpec
    from synth.dataset import RenderConfig, synthesize

    cap = CaptureSpec(motion_blur_px=0.5, blurry_views=0.25)  # 4 views shaken by 4 px
    synthesize("default", tmp_path / "d", RenderConfig(res=128, views=16, spp=8, capture=cap))
    t = json.loads((tmp_path / "d" / "transforms.json").read_text())
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    shaken = [v["motion_px"] > 1 for v in meta["capture"]["views"]]
    # on white, as a camera records them (file_path keeps a transparent background)
    imgs = [imageio.read_image(tmp_path / "d" / f["white_file_path"]) for f in t["frames"]]
    views = verdicts(imgs)
    assert sum(shaken) == 4 and [not v["kept"] for v in views] == shaken
