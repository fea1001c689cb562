"""The hash table's size from what the training images hold, within a memory budget.

Notation. A hash grid has ``L`` levels of ``T = 2^t`` entries with ``F`` features each
(:class:`~nerf.components.encodings.HashGrid` stores ``[L, T, F]`` densely). Training keeps four
float32 numbers per parameter (the weight, its gradient and Adam's two moments), so the table
costs ``16 L T F`` bytes while training.

The table needs one entry per distinct surface cell at the finest level that the images show
detail on; more entries only hold collisions apart that no pixel can tell apart. Two bounds:

* the geometry: ``6 N_max^2`` surface cells of a box of ``N_max`` finest cells per side;
* the images: ``P d / k`` distinct detailed cells, where ``P`` is the number of training pixels,
  ``d`` the fraction of them that show detail (:func:`detail_fraction`: local contrast above what
  noise and JPEG make) and ``k`` the number of training views that see a point
  (:func:`views_per_point`): a pixel observes one footprint-sized cell, ``k`` pixels observe the
  same one.

Up to the preset's size the geometry alone sizes the table; past it the table grows to the smaller
need, up to the largest the budget allows (:func:`table_size_log2`). The decision names the bound
that binds and what the table costs.
"""

from __future__ import annotations

import math

import numpy as np

from nerf.data.loader import Views
from nerf.types import SceneBox
from pipeline.core.imageio import srgb_from_linear

# bytes per table parameter while training: weight, gradient, Adam's first and second moments
TRAIN_BYTES_PER_PARAM = 16
# a pixel shows detail when its 3x3 neighbourhood spans more than this in sRGB luminance: above
# the sensor noise and JPEG ringing of a phone capture (~0.01), below a texture's contrast
DETAIL_CONTRAST = 0.04
# the share of the views whose frustum holds a point that actually see it (the rest face away)
FACING_SHARE = 0.5
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 weights of linear RGB
DETAIL_MAX_IMAGES = 16  # images measured for the detail fraction (evenly spaced)
LOG2_CEILING = 24  # no table beyond 2^24 entries per level, whatever the budget
LOG2_FLOOR = 14  # no table below 2^14 entries per level


def detail_fraction(views: Views, contrast: float = DETAIL_CONTRAST) -> float:
    """The fraction of training pixels (of the foreground where the views have alpha) whose 3x3
    sRGB luminance range exceeds ``contrast``, over at most ``DETAIL_MAX_IMAGES`` images."""
    idx = np.unique(np.linspace(0, len(views) - 1, min(len(views), DETAIL_MAX_IMAGES)).astype(int))
    shown, detailed = 0, 0
    for i in idx:
        lum = srgb_from_linear(views.images[i] @ LUMINANCE)  # [h, w], clipped to [0, 1]
        hi, lo = _range3(lum)
        keep = (
            np.ones(lum.shape, bool) if views.alphas is None else views.alphas[i] >= 0.5
        )  # [h, w]
        shown += int(keep.sum())
        detailed += int(((hi - lo) > contrast)[keep].sum())
    return detailed / shown if shown else 0.0


def _range3(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The max and min of each pixel's 3x3 neighbourhood of ``x`` ``[h, w]`` (edges repeated)."""
    p = np.pad(x, 1, mode="edge")
    h, w = x.shape
    shifts = [p[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)]
    return np.max(shifts, axis=0), np.min(shifts, axis=0)


def views_per_point(views: Views, box: SceneBox, n_points: int = 512, seed: int = 0) -> float:
    """``k``: the median, over points drawn uniformly in ``box``, of the number of training
    cameras that have the point in front of them and inside their image, times ``FACING_SHARE``;
    at least 1."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(box.lo), np.array(box.hi)
    pts = lo + rng.random((n_points, 3)) * (hi - lo)  # [p, 3] world
    seen = np.zeros(n_points)
    for pose, cam in zip(views.poses, views.cams):
        local = (pts - pose[:3, 3]) @ pose[:3, :3]  # [p, 3] OpenGL camera axes: -z forward
        z = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.cx + cam.fl_x * local[:, 0] / z
            v = cam.cy - cam.fl_y * local[:, 1] / z
        seen += (z > 0) & (u >= 0) & (u < cam.w) & (v >= 0) & (v < cam.h)
    return max(1.0, float(np.median(seen)) * FACING_SHARE)


def table_params(log2_t: int, levels: int, features: int) -> int:
    return levels * (1 << log2_t) * features


def table_mb(log2_t: int, levels: int, features: int) -> float:
    """Training memory of a ``[levels, 2^log2_t, features]`` table, in MB (10^6 bytes)."""
    return table_params(log2_t, levels, features) * TRAIN_BYTES_PER_PARAM / 1e6


def largest_within(budget_mb: float, levels: int, features: int) -> int:
    """The largest ``t`` whose table fits ``budget_mb`` (at least 1)."""
    t = 1
    while t < LOG2_CEILING and table_mb(t + 1, levels, features) <= budget_mb:
        t += 1
    return t


def table_size_log2(
    geometry: float, seen: float, preset_log2: int, budget_mb: float, levels: int, features: int
) -> tuple[int, str]:
    """``t`` and the bound that sets it (``"geometry"``, ``"preset"``, ``"images"``, ``"budget"``).

    Up to the preset's size the geometry decides alone (``ceil(log2 geometry)``, at least
    ``LOG2_FLOOR``): a small box needs a small table. Past it the table grows only as far as both
    needs ask (``min(geometry, seen)``) and the budget allows.
    """
    base = int(np.clip(math.ceil(math.log2(max(geometry, 2.0))), LOG2_FLOOR, preset_log2))
    want = math.ceil(math.log2(max(min(geometry, seen), 2.0)))
    if want <= base:
        return base, ("geometry" if base < preset_log2 else "preset")
    top = max(preset_log2, largest_within(budget_mb, levels, features))
    if want > top:
        return top, "budget"
    return want, "images" if seen <= geometry else "geometry"
