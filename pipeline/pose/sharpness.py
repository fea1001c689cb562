"""Blurry-frame rejection before matching: how wide a view's edges are, not how much texture it has.

Grey ``g = 0.299 R + 0.587 G + 0.114 B`` (alpha ignored); ``m_s`` the derivative-of-Gaussian
gradient magnitude at scale ``s`` pixels. The **blur** ``b`` of an edge is the standard deviation,
in pixels, of the Gaussian that turns an ideal step into it. A step of contrast ``C`` has a
gradient peak ``C / sqrt(2 pi (b^2 + s^2))``, so the peak ratio ``rho = m_s1 / m_s2`` at two scales
gives ``b^2 = (s2^2 - rho^2 s1^2) / (rho^2 - 1)`` whatever the contrast or the share of the frame
the edges cover (the gradient ratio of Zhuo & Sim, Pattern Recognition 2011). It is read at the
strongest ``EDGE_FRACTION`` of the non-maximum-suppressed edge points, sub-pixel refined.

A view's ``blur_px`` is the largest, over four edge orientations, of the median blur of that
orientation's edges (camera shake widens only the edges across it); its **sharpness** is
``1 / sqrt(blur_px^2 + 1/12)``. A view with fewer than ``MIN_EDGES`` edge points is kept.

Contract (``tests/pipeline/pose/test_sharpness.py``): contrast, plain surfaces or few large edges
leave ``blur_px`` unchanged; a step blurred by 1 .. 3 px reads within 10 %; a view is rejected only
when **both** ``blur_px >= min_blur_px`` and its **neighbour ratio** (its sharpness over the median
of the up to ``2 k`` views ``i-k .. i+k`` in name order) is below ``min_ratio``: a set soft
throughout keeps its views. ``blur_px`` is in the pixels of the image given (the pose stage's
checks decode at most ``CHECK_MAX_SIDE`` a side). Measurements: docs/results/pose.md (the blur
filter). :func:`laplacian_variance` (content-dependent) stays for ranking the frames of one video
window, where neighbouring frames see the same content.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

LUMA = np.array([0.299, 0.587, 0.114])

SCALE_FINE = 0.7  # s1, pixels
SCALE_COARSE = 1.4  # s2, pixels
EDGE_MARGIN = int(np.ceil(3 * SCALE_COARSE)) + 1  # pixels left out at each border: s2 radius + 1
EDGE_FRACTION = 0.2  # the strongest fraction of the edge points that is measured
MIN_EDGES = 10  # edge points an orientation needs to count (and a view, to be judged)
MAX_BLUR_PX = 4.0  # blurs beyond this read as this (rho -> 1 there)
PIXEL_VARIANCE = 1.0 / 12.0  # a pixel's own box, added to the blur in the sharpness

# (dy, dx) one pixel along a gradient whose angle atan2(gy, gx) mod pi is nearest 0, 45, 90, 135 deg
ORIENTATION_STEPS = ((0, 1), (1, 1), (1, 0), (1, -1))


class BlurScore(NamedTuple):
    """One view's blur measure (NaN fields: too few edge points to judge)."""

    blur_px: float  # b of (1) in the blurriest edge orientation, pixels, in [0, MAX_BLUR_PX]
    sharpness: float  # 1 / sqrt(blur_px^2 + 1/12), 1/px
    orientation_deg: float  # that orientation's edge normal: 0, 45, 90 or 135 degrees
    edges: int  # edge points measured


def grey(img: np.ndarray) -> np.ndarray:
    """``[h, w]`` grey of an ``[h, w]``, ``[h, w, 3]`` or ``[h, w, 4]`` image (alpha ignored)."""
    img = np.asarray(img, np.float64)
    return img if img.ndim == 2 else img[..., :3] @ LUMA if img.shape[-1] >= 3 else img[..., 0]


def laplacian_variance(img: np.ndarray) -> float:
    """``var(L)`` of the 4-neighbour Laplacian ``L = g[y-1, x] + g[y+1, x] + g[y, x-1] +
    g[y, x+1] - 4 g[y, x]`` on the interior (0 for an image under 3 x 3). It grows with the texture
    and the area it covers, so it only ranks views of the same content (one video window)."""
    g = grey(img)
    if g.shape[0] < 3 or g.shape[1] < 3:
        return 0.0
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def gaussian_kernels(s: float) -> tuple[np.ndarray, np.ndarray]:
    """The sampled Gaussian of standard deviation ``s`` (sums to 1) and its derivative (``sum(x k)
    = 1``, so it returns the slope of a ramp), both ``[2 ceil(3 s) + 1]``, centred."""
    r = int(np.ceil(3.0 * s))
    x = np.arange(-r, r + 1, dtype=np.float64)
    gauss = np.exp(-0.5 * (x / s) ** 2)
    deriv = x * gauss
    return gauss / gauss.sum(), deriv / (x * deriv).sum()


def correlate_along(g: np.ndarray, kernel: np.ndarray, axis: int) -> np.ndarray:
    """``out[i] = sum_k kernel[k] g[i + k - r]`` along ``axis`` (``r``: the kernel's radius), the
    image mirrored at its borders; same shape as ``g``."""
    r = len(kernel) // 2
    pad = [(0, 0), (0, 0)]
    pad[axis] = (r, r)
    p = np.pad(g, pad, mode="reflect")
    n = g.shape[axis]
    out = np.zeros_like(g)
    for k, w in enumerate(kernel.astype(g.dtype)):
        out += w * (p[k : k + n] if axis == 0 else p[:, k : k + n])
    return out


def gradient(g: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(gx, gy)``, each ``[h, w]`` and of ``g``'s dtype: the derivative-of-Gaussian gradient
    ``grad_s g`` of a ``[h, w]`` grey image."""
    gauss, deriv = gaussian_kernels(s)
    gx = correlate_along(correlate_along(g, gauss, 0), deriv, 1)
    gy = correlate_along(correlate_along(g, gauss, 1), deriv, 0)
    return gx, gy


def orientation_bins(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """The gradient's orientation, ``[h, w]`` int: 0, 1, 2, 3 for nearest 0, 45, 90, 135 degrees."""
    angle = np.mod(np.arctan2(gy, gx), np.pi)
    return (np.round(angle / (np.pi / 4)).astype(np.int8) % 4).astype(np.int8)


def along_gradient(m: np.ndarray, ys: np.ndarray, xs: np.ndarray, bins: np.ndarray, sign: int):
    """``m`` one pixel from each point ``(ys, xs)`` (``[n]``) along (``sign`` +1) or against (-1)
    its orientation bin; the points must lie at least one pixel inside."""
    dy = np.array([d[0] for d in ORIENTATION_STEPS])[bins]
    dx = np.array([d[1] for d in ORIENTATION_STEPS])[bins]
    return m[ys + sign * dy, xs + sign * dx]


def parabola_peak(centre: np.ndarray, ahead: np.ndarray, behind: np.ndarray) -> np.ndarray:
    """The top of the parabola through three equally spaced samples ``behind, centre, ahead``
    (``[n]``; ``centre`` itself where they are not concave)."""
    curvature = 2.0 * centre - ahead - behind
    concave = curvature > 0
    lift = (ahead - behind) ** 2 / (8.0 * np.where(concave, curvature, 1.0))
    return centre + np.where(concave, lift, 0.0)


def blur_from_ratio(rho2: np.ndarray, s1: float, s2: float) -> np.ndarray:
    """``b`` from (1): the blur of a step whose gradient peaks at scales ``s1 < s2`` have the
    squared ratio ``rho2`` (``[n]``), clipped to ``[0, MAX_BLUR_PX]`` (``rho2 <= 1``: the most).

    >>> round(float(blur_from_ratio(np.array([(1 + 1.4**2) / (1 + 0.7**2)]), 0.7, 1.4)[0]), 6)
    1.0
    """
    wide = rho2 <= 1.0 + 1e-12
    b2 = (s2**2 - rho2 * s1**2) / np.where(wide, 1.0, rho2 - 1.0)
    return np.where(wide, MAX_BLUR_PX, np.sqrt(np.clip(b2, 0.0, MAX_BLUR_PX**2)))


def edge_points(m: np.ndarray, bins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ys, xs)``, each ``[n]``: the local maxima of ``m`` (``[h, w]``) along their orientation
    ``bins``, ``EDGE_MARGIN`` pixels inside, the strongest ``EDGE_FRACTION`` of them."""
    h, w = m.shape
    ys, xs = np.nonzero(m[EDGE_MARGIN : h - EDGE_MARGIN, EDGE_MARGIN : w - EDGE_MARGIN] > 0)
    ys, xs = ys + EDGE_MARGIN, xs + EDGE_MARGIN
    centre, b = m[ys, xs], bins[ys, xs]
    is_max = (centre >= along_gradient(m, ys, xs, b, 1)) & (
        centre > along_gradient(m, ys, xs, b, -1)
    )
    ys, xs, centre = ys[is_max], xs[is_max], centre[is_max]
    if len(centre) == 0:
        return ys, xs
    strong = centre >= np.quantile(centre, 1.0 - EDGE_FRACTION)
    return ys[strong], xs[strong]


def blur_score(img: np.ndarray) -> BlurScore:
    """The blur of a ``[h, w]``, ``[h, w, 3]`` or ``[h, w, 4]`` image: its edge points' blur (1) in
    the blurriest orientation, with its sharpness (module docstring)."""
    g = grey(img).astype(np.float32)  # float32 halves the memory of a 12 MP photo's gradients
    nan = BlurScore(float("nan"), float("nan"), float("nan"), 0)
    if min(g.shape) <= 2 * EDGE_MARGIN + 2:
        return nan
    m1 = np.hypot(*gradient(g, SCALE_FINE))
    gx2, gy2 = gradient(g, SCALE_COARSE)
    m2, bins = np.hypot(gx2, gy2), orientation_bins(gx2, gy2)
    del gx2, gy2
    ys, xs = edge_points(m2, bins)
    if len(ys) < MIN_EDGES:
        return nan._replace(edges=len(ys))
    b = bins[ys, xs]
    peaks = [
        parabola_peak(m[ys, xs], along_gradient(m, ys, xs, b, 1), along_gradient(m, ys, xs, b, -1))
        for m in (m1, m2)
    ]
    rho2 = (peaks[0].astype(np.float64) / peaks[1]) ** 2  # [n]
    blur = blur_from_ratio(rho2, SCALE_FINE, SCALE_COARSE)  # [n]
    medians = {k: float(np.median(blur[b == k])) for k in range(4) if (b == k).sum() >= MIN_EDGES}
    k = max(medians, key=medians.get) if medians else int(np.bincount(b, minlength=4).argmax())
    worst = medians[k] if medians else float(np.median(blur))
    return BlurScore(worst, sharpness_from_blur(worst), 45.0 * k, len(ys))


def sharpness_from_blur(blur_px: float) -> float:
    """``1 / sqrt(blur_px^2 + 1/12)``: one over an edge's width with the pixel's box, 1/px."""
    return float(1.0 / np.sqrt(blur_px**2 + PIXEL_VARIANCE))


def neighbour_ratios(scores: list[float], k: int = 2) -> list[float]:
    """Each score over the median of its up to ``2 k`` neighbours in list order (NaN neighbours are
    left out; inf when they are all 0; NaN for a NaN score or no neighbour to compare with)."""
    out = []
    for i, s in enumerate(scores):
        nb = [scores[j] for j in range(max(0, i - k), min(len(scores), i + k + 1)) if j != i]
        nb = [x for x in nb if np.isfinite(x)]
        ref = float(np.median(nb)) if nb else float("nan")
        out.append(s / ref if ref > 0 else float("inf") if ref == 0 else float("nan"))
    return out


def blurry_views(
    names: list[str],
    scores: list[BlurScore],
    min_ratio: float,
    min_blur_px: float,
    k: int = 2,
) -> list[dict]:
    """Per view (input order): ``{"name", "sharpness", "neighbour_ratio", "kept", "reason",
    "blur_px", "orientation_deg", "edges"}`` (None for what could not be measured); views are
    ranked in name order for the neighbours, and rejected when both their blur is at least
    ``min_blur_px`` and their neighbour ratio below ``min_ratio``."""
    order = sorted(range(len(names)), key=lambda i: names[i])
    ratios = dict(zip(order, neighbour_ratios([scores[i].sharpness for i in order], k)))
    out = []
    for i, (n, s) in enumerate(zip(names, scores)):
        r = ratios[i]
        kept = not (s.blur_px >= min_blur_px and r < min_ratio)  # False only when both are finite
        out.append(
            {
                "name": n,
                "sharpness": finite_or_none(s.sharpness),
                "neighbour_ratio": finite_or_none(r),
                "kept": kept,
                "reason": None
                if kept
                else f"blurry: its edges are blurred by {s.blur_px:.2f} px (Gaussian sigma across "
                f"the {s.orientation_deg:.0f} degree edges; rejected from {min_blur_px:g} px) and "
                f"its sharpness is {r:.0%} of its neighbours' median (rejected below "
                f"{min_ratio:.0%})",
                "blur_px": finite_or_none(s.blur_px),
                "orientation_deg": finite_or_none(s.orientation_deg),
                "edges": int(s.edges),
            }
        )
    return out


def finite_or_none(x: float) -> float | None:
    """``x`` as a float, or None where it is NaN or infinite (JSON has neither)."""
    return float(x) if np.isfinite(x) else None
