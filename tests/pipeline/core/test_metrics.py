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
    assert metrics.mask_iou(
        np.array([[1.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 0.0]])
    ) == pytest.approx(0.5)


def test_psnr_of_a_broken_mse_is_nan_not_a_perfect_score():
    assert math.isnan(metrics.psnr_from_mse(float("nan")))
    assert math.isnan(metrics.psnr_from_mse(float("inf")))
    assert metrics.psnr_from_mse(0.0) == metrics.PSNR_CAP
    assert metrics.psnr_from_mse(0.01) == pytest.approx(20.0)
    with pytest.raises(metrics.MetricError, match="cannot be negative"):
        metrics.psnr_from_mse(-1e-3)


def test_lab_of_reference_colours():
    """Published CIELAB (D65) values of the sRGB primaries and white; grey has no chroma."""
    lab = metrics.lab_from_srgb(np.array([[1.0, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]))
    np.testing.assert_allclose(
        lab,
        [
            [100, 0, 0],
            [53.24, 80.09, 67.20],
            [87.73, -86.18, 83.18],
            [32.30, 79.19, -107.86],
            [0, 0, 0],
        ],
        atol=0.02,
    )
    grey = metrics.lab_from_srgb(np.full((4, 3), 0.37))
    np.testing.assert_allclose(grey[:, 1:], 0, atol=1e-9)


def test_colour_errors_closed_forms():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (8, 8, 3))
    assert metrics.colour_errors(img, img) == {"delta_e": 0.0, "chroma_bias": 0.0}
    # two greys differ in L* only: delta E is that L* difference, chroma bias 0
    e = metrics.colour_errors(np.full((2, 2, 3), 0.5), np.full((2, 2, 3), 0.2))
    dl = metrics.lab_from_srgb(np.full(3, 0.5))[0] - metrics.lab_from_srgb(np.full(3, 0.2))[0]
    assert e["delta_e"] == pytest.approx(dl) and e["chroma_bias"] == pytest.approx(0.0, abs=1e-9)
    # pulling colours towards their grey (desaturation) gives a negative chroma bias,
    # growing with the pull
    lum = img @ [0.2126, 0.7152, 0.0722]
    biases = [
        metrics.colour_errors(img * (1 - k) + k * lum[..., None], img)["chroma_bias"]
        for k in (0.2, 0.5, 0.8)
    ]
    assert biases[0] < 0 and biases[2] < biases[1] < biases[0]
