"""Image and depth metrics with explicit conventions.

* Images are ``[h, w, 3]`` float in ``[0, 1]``. nerflab reports PSNR and SSIM on **sRGB-encoded**
  images (as the NeRF literature does with 8-bit PNGs), composited over the run's background.
* PSNR = ``-10 log10(MSE)`` for peak value 1; identical images have MSE 0 and PSNR is capped at
  :data:`PSNR_CAP` = 100 dB (reported, never infinite, so tables and means stay finite).
* SSIM: scikit-image's ``structural_similarity`` with ``channel_axis=-1``, ``data_range=1`` and
  the Gaussian-weighted window of Wang et al. 2004 (sigma 1.5), as used by NeRF evaluations.
* Depth: abs-rel = mean(|d - d*| / d*) and RMSE over pixels where the truth has a surface (d* > 0)
  and the prediction is defined; mask IoU of predicted opacity > 0.5 against the true mask.
* Colour: CIELAB (CIE 1976, D65 white, 2-degree observer) from the sRGB-encoded images through the
  IEC 61966-2-1 decoding and the sRGB primaries' XYZ matrix. ``delta_e``: the mean CIE76 colour
  difference ``|Lab_pred - Lab_truth|`` over pixels (about 2.3 is a just-noticeable difference);
  ``chroma_bias``: the mean of ``C*_pred - C*_truth`` (``C* = sqrt(a*^2 + b*^2)``), negative when
  the prediction is desaturated (greyer than the truth), the defect PSNR hardly sees.
Inputs of mismatched shapes or with non-finite values are rejected with a clear error.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.errors import NerflabError

PSNR_CAP = 100.0


class MetricError(NerflabError, ValueError):
    pass


def _check_pair(a: np.ndarray, b: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise MetricError(f"{what}: shapes differ: prediction {a.shape} vs truth {b.shape}")
    if a.size == 0:
        raise MetricError(f"{what}: empty images")
    for name, x in (("prediction", a), ("truth", b)):
        if not np.isfinite(x).all():
            raise MetricError(
                f"{what}: {name} has {int((~np.isfinite(x)).sum())} non-finite values"
            )
    return a, b


def psnr_from_mse(mse: float) -> float:
    """``-10 log10(mse)`` for images in [0, 1], capped at ``PSNR_CAP`` for (near-)identical images.

    A NaN or infinite MSE gives NaN (never a capped "perfect" score); a negative one is an error.
    """
    mse = float(mse)
    if not math.isfinite(mse):
        return math.nan
    if mse < 0:
        raise MetricError(f"psnr: a mean squared error cannot be negative, got {mse}")
    return PSNR_CAP if mse <= 10 ** (-PSNR_CAP / 10) else min(PSNR_CAP, -10.0 * math.log10(mse))


def psnr(pred: np.ndarray, truth: np.ndarray) -> float:
    a, b = _check_pair(pred, truth, "psnr")
    return psnr_from_mse(float(np.mean((a - b) ** 2)))


def ssim(pred: np.ndarray, truth: np.ndarray) -> float:
    from skimage.metrics import structural_similarity

    a, b = _check_pair(pred, truth, "ssim")
    if a.ndim != 3:
        raise MetricError(f"ssim: expected [h, w, c] images, got {a.shape}")
    side = min(a.shape[:2])
    if side < 3:
        raise MetricError(f"ssim: images of {a.shape[:2]} are smaller than the 3x3 window")
    # the gaussian window (sigma 1.5) spans 11 pixels; a smaller image gets the largest odd window
    # that fits, its sigma shrunk with it (a multi-scale benchmark's 1/8 images)
    win = min(SSIM_WINDOW, side if side % 2 else side - 1)
    return float(
        structural_similarity(
            a,
            b,
            channel_axis=-1,
            data_range=1.0,
            gaussian_weights=True,
            sigma=1.5 * win / SSIM_WINDOW,
            win_size=win,
            use_sample_covariance=False,
        )
    )


SSIM_WINDOW = 11  # skimage's gaussian window for sigma 1.5: 2 * int(3.5 sigma + 0.5) + 1


def depth_errors(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """abs-rel and RMSE over pixels with a true surface (and ``valid``, if given)."""
    a, b = _check_pair(pred, truth, "depth")
    m = b > 0
    if valid is not None:
        m &= np.asarray(valid, bool)
    if not m.any():
        return {"abs_rel": None, "rmse": None, "n_pixels": 0}
    d = a[m] - b[m]
    return {
        "abs_rel": float(np.mean(np.abs(d) / b[m])),
        "rmse": float(np.sqrt(np.mean(d**2))),
        "n_pixels": int(m.sum()),
    }


def mask_iou(
    pred_opacity: np.ndarray, true_mask: np.ndarray, threshold: float = 0.5
) -> float | None:
    a, b = _check_pair(pred_opacity, true_mask, "mask_iou")
    p, t = a > threshold, b > 0.5
    union = (p | t).sum()
    return float((p & t).sum() / union) if union else None


# sRGB (linear, D65) -> CIE XYZ, IEC 61966-2-1; rows X, Y, Z
_XYZ_FROM_LINEAR_SRGB = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
_D65_WHITE = _XYZ_FROM_LINEAR_SRGB.sum(1)  # XYZ of sRGB (1, 1, 1): the reference white
_LAB_EPS = (6 / 29) ** 3  # below it the CIELAB curve is the linear segment


def lab_from_srgb(img: np.ndarray) -> np.ndarray:
    """``[..., 3]`` CIELAB (L* in [0, 100]) of sRGB-encoded ``[..., 3]`` values in [0, 1]."""
    v = np.clip(np.asarray(img, np.float64), 0.0, 1.0)
    linear = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    t = (linear @ _XYZ_FROM_LINEAR_SRGB.T) / _D65_WHITE
    f = np.where(t > _LAB_EPS, np.cbrt(t), t / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack(
        [116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1
    )


def colour_errors(pred: np.ndarray, truth: np.ndarray) -> dict:
    """``{"delta_e": mean CIE76 difference, "chroma_bias": mean C*_pred - C*_truth}`` of two sRGB
    images."""
    a, b = _check_pair(pred, truth, "colour")
    if a.shape[-1] != 3:
        raise MetricError(f"colour: expected [..., 3] images, got {a.shape}")
    la, lb = lab_from_srgb(a), lab_from_srgb(b)
    chroma_a, chroma_b = np.hypot(la[..., 1], la[..., 2]), np.hypot(lb[..., 1], lb[..., 2])
    return {
        "delta_e": float(np.mean(np.linalg.norm(la - lb, axis=-1))),
        "chroma_bias": float(np.mean(chroma_a - chroma_b)),
    }


def flicker(frames) -> float:
    """Temporal flicker of ``T >= 2`` frames (``[T, h, w, c]`` or ``[T, h, w]``, or a sequence of
    equal-shaped images; sRGB values in [0, 1], what a viewer sees):
    ``1 / (T - 1) sum_t mean |I_{t+1} - I_t|``. A static scene under a slow camera move changes
    little from frame to frame; aliasing adds shimmer on top, so a render's flicker is read against
    the ground truth's own along the same path.

    >>> flicker([np.zeros((2, 2, 3)), np.ones((2, 2, 3)), np.zeros((2, 2, 3))])
    1.0
    """
    shapes = {np.shape(f) for f in frames}
    if len(shapes) != 1:
        raise MetricError(f"flicker: the frames must share one shape, got {sorted(shapes)}")
    f = np.asarray(frames, np.float64)
    if f.ndim not in (3, 4) or len(f) < 2:
        raise MetricError(f"flicker: expected [T >= 2, h, w(, c)] frames, got {f.shape}")
    return float(np.mean(np.abs(np.diff(f, axis=0))))
