"""The table-size rule (nerf/adaptive/capacity.py) on closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from nerf.adaptive import capacity
from nerf.data.loader import Views
from nerf.types import SceneBox
from pipeline.core.conventions import Pinhole


def _views(images: np.ndarray, alphas=None, poses=None, cams=None) -> Views:
    n = len(images)
    return Views(
        names=[f"v{i}" for i in range(n)],
        images=images.astype(np.float32),
        alphas=alphas,
        poses=np.stack([np.eye(4)] * n) if poses is None else poses,
        cams=cams or [Pinhole(50.0, 50.0, 32.0, 32.0, 64, 64)] * n,
    )


def test_detail_fraction_of_flat_checkered_and_half_and_half_images():
    flat = np.full((2, 64, 64, 3), 0.3)
    assert capacity.detail_fraction(_views(flat)) == 0.0
    checker = (np.indices((64, 64)).sum(0) % 2)[None, :, :, None] * np.ones((2, 1, 1, 3))
    assert capacity.detail_fraction(_views(checker * 0.8)) == 1.0
    half = flat.copy()
    half[:, :, 32:] = checker[:, :, 32:] * 0.8
    # the flat column beside the checkered half sees its contrast too: 33 of 64 columns
    assert capacity.detail_fraction(_views(half)) == pytest.approx(33 / 64)
    # noise well below the contrast threshold is no detail
    rng = np.random.default_rng(0)
    noisy = np.clip(flat + rng.normal(0, 0.001, flat.shape), 0, 1)
    assert capacity.detail_fraction(_views(noisy)) == 0.0
    # with alpha, only the foreground counts: the checkered half alone
    alphas = np.zeros((2, 64, 64), np.float32)
    alphas[:, :, 40:] = 1.0
    assert capacity.detail_fraction(_views(half, alphas=alphas)) == 1.0


def _looking_at_origin(eye: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world at ``eye`` looking at the origin, z up."""
    back = eye / np.linalg.norm(eye)  # +z of the camera points away from the target
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, :3] = np.stack([right, up, back], 1)
    m[:3, 3] = eye
    return m


def test_views_per_point_is_half_the_cameras_that_frame_the_box():
    ring = [4 * np.array([np.cos(a), np.sin(a), 0.3]) for a in np.linspace(0, 2 * np.pi, 20, False)]
    poses = np.stack([_looking_at_origin(e) for e in ring])
    box = SceneBox(lo=(-0.5, -0.5, -0.5), hi=(0.5, 0.5, 0.5))
    images = np.zeros((20, 64, 64, 3))
    # a wide lens frames the whole box from every camera: k = 20 x FACING_SHARE
    assert capacity.views_per_point(_views(images, poses=poses), box) == 20 * capacity.FACING_SHARE
    # cameras facing away frame nothing: k is at least 1
    away = poses.copy()
    away[:, :3, :2] *= -1  # turned half a turn about their own y axis: x and z flip
    away[:, :3, 2] *= -1
    away[:, :3, 1] *= -1
    assert capacity.views_per_point(_views(images, poses=away), box) == 1.0


def test_table_memory_and_the_largest_table_a_budget_holds():
    # 12 levels x 2^17 entries x 2 features x 16 bytes
    assert capacity.table_mb(17, 12, 2) == pytest.approx(12 * 2**17 * 2 * 16 / 1e6)
    assert capacity.largest_within(256.0, 12, 2) == 19  # 201 MB; 2^20 would be 403 MB
    assert capacity.largest_within(512.0, 16, 2) == 19  # 268 MB; 2^20 would be 537 MB
    assert capacity.largest_within(1e12, 1, 1) == capacity.LOG2_CEILING


@pytest.mark.parametrize(
    "geometry, seen, expected",
    [
        (6 * 40**2, 1e9, (14, "geometry")),  # a tiny box: the floor
        (6 * 100**2, 1e9, (16, "geometry")),  # 60,000 cells: 2^16, below the preset
        (6 * 4096**2, 2e4, (17, "preset")),  # the images show little: the preset's size
        (6 * 4096**2, 2.0e5, (18, "images")),  # 2^17.6 distinct cells
        (6 * 4096**2, 3e6, (19, "budget")),  # 2^21.5 wanted, 256 MB holds 2^19
        (3.0e5, 1e9, (19, "geometry")),  # the images would take more than the box holds
    ],
)
def test_table_size_rule(geometry, seen, expected):
    assert capacity.table_size_log2(geometry, seen, 17, 256.0, 12, 2) == expected


def test_the_table_budget_flag_reaches_the_config_of_hash_grid_presets_only():
    from pipeline.commands.main import build_parser
    from pipeline.commands.train import config_from_args
    from pipeline.core.errors import ConfigError

    def cfg(*extra):
        return config_from_args(build_parser().parse_args(["train", "d", "--out", "/nx/r", *extra]))

    assert cfg().field.table_budget_mb == 256.0
    assert cfg("--table-budget-mb", "900").field.table_budget_mb == 900.0
    assert cfg("--preset", "balanced").field.table_budget_mb == 512.0
    with pytest.raises(ConfigError):
        cfg("--preset", "paper-small", "--table-budget-mb", "900")


def test_the_probe_fits_the_presets_table_where_the_rule_grew_it():
    from nerf import config as C
    from nerf.adaptive.resolve import probe_config

    fast = C.get_preset("fast")
    grown = C.replace(fast, field={"log2_table_size": 19})
    assert probe_config(grown, fast).field.log2_table_size == 17
    shrunk = C.replace(fast, field={"log2_table_size": 15})  # a small box: the rule's own size
    assert probe_config(shrunk, fast).field.log2_table_size == 15
    paper = C.get_preset("paper-small")
    assert probe_config(paper, paper) is paper  # no table
