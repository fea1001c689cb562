"""instant-ngp's scene-box keys, written and read by the stages (no third-party import).

instant-ngp maps a transforms.json position ``p`` (OpenGL camera-to-world, our frame) into its
unit cube by ``x_ngp = scale * p + offset`` (``nerf_matrix_to_ngp``: the offset is added before its
axes are cycled, so ``offset`` is in our axes; defaults ``scale = 0.33``, ``offset = 0.5``), and
bounds the scene by the cube of side ``aabb_scale`` (a power of two, 1 to 128) centred on
``(0.5, 0.5, 0.5)``. In our frame that cube is ``[(0.5 - aabb_scale / 2 - offset) / scale,
(0.5 + aabb_scale / 2 - offset) / scale]`` per axis (:func:`box_from_ngp`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

NGP_SCALE = 0.33  # instant-ngp's default scale
NGP_OFFSET = (0.5, 0.5, 0.5)  # instant-ngp's default offset
NGP_MAX_AABB_SCALE = 128


def ngp_aabb_scale(lo, hi, scale: float = NGP_SCALE) -> int:
    """The smallest power of two (1 to 128) whose instant-ngp cube, at ``scale`` and the default
    offset (centred on our origin), holds the box ``[lo, hi]``."""
    half = float(np.max(np.abs(np.r_[np.asarray(lo, float), np.asarray(hi, float)])))
    k = 1
    while k < NGP_MAX_AABB_SCALE and 2.0 * scale * half > k:
        k *= 2
    return k


def ngp_keys(lo, hi) -> dict:
    """``aabb_scale`` of the box ``[lo, hi]`` with the ``scale`` and ``offset`` it assumes, and
    ``is_fisheye``."""
    return {
        "aabb_scale": ngp_aabb_scale(lo, hi),
        "scale": NGP_SCALE,
        "offset": list(NGP_OFFSET),
        "is_fisheye": False,
    }


def box_from_ngp(meta: Mapping) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo [3], hi [3])`` in the transforms.json frame of instant-ngp's ``aabb_scale`` cube (with
    its ``scale`` / ``offset``, defaults where absent); None without ``aabb_scale``.

    Example: ``aabb_scale = 1`` at the defaults is the cube of half-side ``0.5 / 0.33 = 1.515``.
    """
    if "aabb_scale" not in meta:
        return None
    k = float(meta["aabb_scale"])
    scale = float(meta.get("scale", NGP_SCALE))
    offset = np.asarray(meta.get("offset", NGP_OFFSET), np.float64).reshape(3)
    if not (k > 0 and scale > 0 and np.isfinite(offset).all()):
        raise ValueError(
            f"aabb_scale = {k}, scale = {scale}, offset = {offset.tolist()}: not an instant-ngp box"
        )
    return (0.5 - 0.5 * k - offset) / scale, (0.5 + 0.5 * k - offset) / scale
