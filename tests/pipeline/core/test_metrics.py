import math

import numpy as np
import pytest

from pipeline.core import metrics


def test_psnr_of_known_mse():
    a = np.zeros((8, 8, 3))
    b = np.full((8, 8, 3), 0.1)  # MSE = 0.01
    assert metrics.psnr(a, b) == pytest.approx(20.0)
    rng = np.random.default_rng(0)
    x, y = rng.random((16, 16, 3)), rng.random((16, 16, 3))
    assert metrics.psnr(x, y) == pytest.approx(-10 * math.log10(np.mean((x - y) ** 2)))


def test_identical_images_give_ssim_one_and_capped_psnr():
    x = np.random.default_rng(1).random((32, 32, 3))
    assert metrics.ssim(x, x) == pytest.approx(1.0)
    assert metrics.psnr(x, x) == metrics.PSNR_CAP


def test_ssim_drops_with_noise():
    rng = np.random.default_rng(2)
    u = np.linspace(0, 1, 32)
    x = np.stack([*np.meshgrid(u, u), np.outer(u, u)], -1) * 0.8 + 0.1  # smooth structure
    light = metrics.ssim(np.clip(x + rng.normal(0, 0.02, x.shape), 0, 1), x)
    heavy = metrics.ssim(np.clip(x + rng.normal(0, 0.2, x.shape), 0, 1), x)
    assert 1.0 > light > heavy and heavy < 0.5


@pytest.mark.parametrize("fn", [metrics.psnr, metrics.ssim])
def test_rejects_mismatched_and_non_finite(fn):
    with pytest.raises(metrics.MetricError, match="shapes differ"):
        fn(np.zeros((8, 8, 3)), np.zeros((8, 9, 3)))
    bad = np.zeros((8, 8, 3))
    bad[0, 0, 0] = np.nan
    with pytest.raises(metrics.MetricError, match="non-finite"):
        fn(bad, np.zeros((8, 8, 3)))


def test_depth_errors_and_iou():
    truth = np.array([[0.0, 2.0], [4.0, 0.0]])
    pred = np.array([[5.0, 2.2], [3.6, 1.0]])
    e = metrics.depth_errors(pred, truth)
    assert e["n_pixels"] == 2
    assert e["abs_rel"] == pytest.approx((0.1 + 0.1) / 2)
    assert e["rmse"] == pytest.approx(math.sqrt((0.04 + 0.16) / 2))
    assert metrics.mask_iou(np.array([[1.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 0.0]])) == pytest.approx(0.5)


def test_psnr_of_a_broken_mse_is_nan_not_a_perfect_score():
    assert math.isnan(metrics.psnr_from_mse(float("nan")))
    assert math.isnan(metrics.psnr_from_mse(float("inf")))
    assert metrics.psnr_from_mse(0.0) == metrics.PSNR_CAP
    assert metrics.psnr_from_mse(0.01) == pytest.approx(20.0)
    with pytest.raises(metrics.MetricError, match="cannot be negative"):
        metrics.psnr_from_mse(-1e-3)
