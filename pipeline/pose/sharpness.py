"""Blurry-frame rejection before matching.

Notation. The grey image is ``g = 0.299 R + 0.587 G + 0.114 B`` (code values in [0, 1]); its
Laplacian is the 4-neighbour stencil on the interior pixels,
``L = g[i-1, j] + g[i+1, j] + g[i, j-1] + g[i, j+1] - 4 g[i, j]``. The **sharpness** of a view is
``var(L)``: blur removes the high frequencies the Laplacian responds to (a Gaussian blur of standard
deviation ``s`` pixels scales the Laplacian's response to a frequency ``w`` by
``w^2 exp(-s^2 w^2 / 2)``), so a blurred frame scores far below its neighbours.

A frame is compared with its neighbours, not with a fixed number: sharpness depends on the content.
The **neighbour ratio** of view ``i`` (views in name order, as a capture names them) is its
sharpness over the median sharpness of the up to ``2 k`` views ``i-k .. i+k`` other than ``i``; a
view is rejected as blurry when its ratio is below ``min_ratio``.
"""

from __future__ import annotations

import numpy as np

LUMA = np.array([0.299, 0.587, 0.114])


def grey(img: np.ndarray) -> np.ndarray:
    """``[h, w]`` grey of an ``[h, w]``, ``[h, w, 3]`` or ``[h, w, 4]`` image (alpha ignored)."""
    img = np.asarray(img, np.float64)
    return img if img.ndim == 2 else img[..., :3] @ LUMA if img.shape[-1] >= 3 else img[..., 0]


def laplacian_variance(img: np.ndarray) -> float:
    """``var(L)`` of the 4-neighbour Laplacian of the grey image (0 for an image under 3 x 3)."""
    g = grey(img)
    if g.shape[0] < 3 or g.shape[1] < 3:
        return 0.0
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def neighbour_ratios(scores: list[float], k: int = 2) -> list[float]:
    """Each score over the median of its up to ``2 k`` neighbours in list order (inf when they are
    all 0)."""
    out = []
    for i, s in enumerate(scores):
        nb = [scores[j] for j in range(max(0, i - k), min(len(scores), i + k + 1)) if j != i]
        ref = float(np.median(nb)) if nb else s
        out.append(s / ref if ref > 0 else float("inf"))
    return out


def blurry_views(names: list[str], scores: list[float], min_ratio: float, k: int = 2) -> list[dict]:
    """Per view (input order): ``{"name", "sharpness", "neighbour_ratio", "kept", "reason"}``; views
    are ranked in name order for the neighbours."""
    order = sorted(range(len(names)), key=lambda i: names[i])
    ratios = dict(zip(order, neighbour_ratios([scores[i] for i in order], k)))
    out = []
    for i, (n, s) in enumerate(zip(names, scores)):
        r = ratios[i]
        kept = bool(r >= min_ratio)
        out.append(
            {
                "name": n,
                "sharpness": float(s),
                "neighbour_ratio": float(r) if np.isfinite(r) else None,
                "kept": kept,
                "reason": None
                if kept
                else f"blurry: sharpness (variance of the Laplacian) {s:.3g} is {r:.0%} of its "
                f"neighbours' median (rejected below {min_ratio:.0%})",
            }
        )
    return out
