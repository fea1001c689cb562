"""A plain-colour background without alpha, found from the border pixels and made transparent.

Photos of an object on a sheet of white paper, product shots, renders saved without alpha: the
object stands on one colour that fills the image border. Without alpha the field has to explain
that colour as matter and fills the frustum with it. When the border of (nearly) every training
view is one colour, that colour is the background: the pixels of that colour connected to the
border become transparent (alpha 0; every other pixel 1), and the data is then treated as an
RGBA capture over that colour (silhouettes bound the box, the background is fixed).

Test, per view ``[h, w, 3]`` linear: the border band (:data:`BAND` of the shorter side, at least
one pixel) has a median colour ``c``; the view is plain when at least :data:`BORDER_SHARE` of its
border pixels lie within :data:`TOLERANCE` of ``c`` (largest channel difference). The data has a
plain background when :data:`VIEW_SHARE` of the training views are plain and their colours agree
within the tolerance.
"""

from __future__ import annotations

import numpy as np

BAND = 0.02  # border band width, as a fraction of the shorter side
TOLERANCE = 0.03  # linear colour difference (largest channel) that still counts as the background
BORDER_SHARE = 0.9  # a plain view's border: this share of its pixels within the tolerance
VIEW_SHARE = 0.9  # a plain background: this share of the training views plain, one colour


def border_pixels(img: np.ndarray) -> np.ndarray:
    """``[m, 3]`` the pixels of the border band of ``img`` ``[h, w, 3]``."""
    h, w = img.shape[:2]
    b = max(1, int(round(BAND * min(h, w))))
    return np.concatenate(
        [img[:b].reshape(-1, 3), img[-b:].reshape(-1, 3), img[b:-b, :b].reshape(-1, 3),
         img[b:-b, -b:].reshape(-1, 3)]
    )  # fmt: skip


def view_border_colour(img: np.ndarray) -> tuple[np.ndarray, float]:
    """The border's median colour ``[3]`` and the share of border pixels within the tolerance."""
    px = border_pixels(img)
    c = np.median(px, axis=0)
    return c, float(np.mean(np.max(np.abs(px - c), axis=-1) <= TOLERANCE))


def plain_background(images: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The background colour ``[3]`` of views ``[n, h, w, 3]`` (None when it is not plain) and
    what was measured."""
    if len(images) == 0:
        return None, "no views"
    found = [view_border_colour(im) for im in images]
    plain = [c for c, share in found if share >= BORDER_SHARE]
    if len(plain) < VIEW_SHARE * len(images):
        return None, (
            f"{len(plain)} of {len(images)} views have a plain border (need {VIEW_SHARE:.0%})"
        )
    c = np.median(np.stack(plain), axis=0)
    agree = sum(float(np.max(np.abs(p - c))) <= TOLERANCE for p in plain)
    if agree < VIEW_SHARE * len(images):
        return None, f"the plain borders of {len(plain)} views differ in colour"
    return c.astype(np.float32), (
        f"{len(plain)} of {len(images)} views have a border of one colour "
        f"({', '.join(f'{x:.3f}' for x in c)} linear)"
    )


def background_alpha(img: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """``[h, w]`` alpha: 0 where a pixel is within the tolerance of ``colour`` and connected to the
    border through such pixels, else 1."""
    from scipy import ndimage

    near = np.max(np.abs(img - np.asarray(colour, img.dtype)), axis=-1) <= TOLERANCE  # [h, w]
    labels, _ = ndimage.label(near)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, edge[edge > 0])
    return (~outside).astype(np.float32)
