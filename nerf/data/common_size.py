"""One image size per split, for views taken by several cameras or held both ways.

A split's views are stacked into one ``[n, h, w, 4]`` array, so a split whose images differ in size
(portrait and landscape shots, photos from several cameras) is brought to its most common size
``W x H`` without changing what any pixel sees:

- a view whose long side lies the other way is turned by a quarter (:func:`quarter_turn`): the
  pixels rotate counter-clockwise, the camera rolls with them (``pose @ ROLL``, the focal lengths
  and principal point swap sides); exact, no resampling;
- a view still of another size is area-resampled to ``W x H`` and its camera resized with it
  (:meth:`pipeline.core.conventions.Pinhole.resized`: each axis scaled by its own factor, which a
  pinhole camera represents exactly).

Frames: OpenGL camera-to-world poses (+X right, +Y up, -Z forward); pixel ``(u, v)`` with ``u``
rightwards and ``v`` downwards from the top-left corner.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from pipeline.core.conventions import Pinhole
from pipeline.core.imageio import resize_area

# The camera rolled with a counter-clockwise quarter turn of its image: a camera direction
# (a, b, -1) of pixel (u, v) becomes (-b, a, -1) for the turned pixel (u', v') = (v, W - u).
ROLL = np.array(
    [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def quarter_turn(
    img: np.ndarray, pose: np.ndarray, cam: Pinhole
) -> tuple[np.ndarray, np.ndarray, Pinhole]:
    """``img`` ``[h, w, c]`` turned counter-clockwise to ``[w, h, c]``, with the pose and camera
    that see the same world ray at every pixel.

    Raises:
        ValueError: a lens with tangential terms (p1, p2), which a turn would change.
    """
    d = cam.distortion
    if d.p1 or d.p2:
        raise ValueError("a camera with tangential distortion (p1, p2) cannot be turned")
    turned = Pinhole(cam.fl_y, cam.fl_x, cam.cy, cam.w - cam.cx, cam.h, cam.w, d)
    return np.ascontiguousarray(np.rot90(img, 1)), pose @ ROLL, turned


def common_size(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """The most common ``(h, w)`` (the first seen among equals)."""
    return Counter(sizes).most_common(1)[0][0]


def to_size(
    img: np.ndarray, pose: np.ndarray, cam: Pinhole, h: int, w: int
) -> tuple[np.ndarray, np.ndarray, Pinhole, str]:
    """A view brought to ``[h, w, c]`` (turned when its long side lies the other way and its lens
    allows, then resampled if its size still differs) and what was done (``""`` when nothing)."""
    done = []
    landscape, wanted_landscape = img.shape[1] >= img.shape[0], w >= h
    if landscape != wanted_landscape and img.shape[0] != img.shape[1]:
        try:
            img, pose, cam = quarter_turn(img, pose, cam)
            done.append("turned a quarter")
        except ValueError:
            pass
    if img.shape[:2] != (h, w):
        done.append(f"resampled from {img.shape[1]}x{img.shape[0]}")
        img, cam = resize_area(img, w, h), cam.resized(w, h)
    return img, pose, cam, ", ".join(done)
