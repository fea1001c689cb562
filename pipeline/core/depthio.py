"""Depth maps as files: float32 ``.npy`` in scene units, and 16-bit PNGs in a recorded unit.

``z_depth`` throughout (along the optical axis, 0 = no surface). A 16-bit PNG holds
``round(z_depth / unit)``; the unit is the dataset's ``depth_unit_scale_factor`` (transforms.json,
top level), nerfstudio's name for it: its parser multiplies PNG values by that factor, 1e-3 by
default, so a PNG in millimetres (unit 1e-3) reads as true depth in nerfstudio without a flag. A
scene deeper than 65.535 units gets the next power of ten (1e-2, ...) instead, and nerfstudio then
needs ``--depth-unit-scale-factor`` set to the recorded value. The quantisation error is at most
``unit / 2`` (0.5 mm at 1e-3); the ``.npy`` keeps the exact values.

A ``.npy`` is read as scene units whatever the factor says (ours always are; nerfstudio would scale
``.npy`` too, which is why the PNG, not the ``.npy``, is what ``depth_file_path`` names).

A frame of transforms.json names its depth with ``depth_file_path`` (the PNG nerfstudio reads, or a
``.npy`` in datasets written before format 2) and, in ours, ``depth_npy_path`` (the exact float
values): :func:`exact_depth_path` picks the exact one, :func:`read_frame_depth` reads the best there
is.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.core.errors import NerflabError

DEPTH_PNG_MAX = 65535  # largest 16-bit value; 0 means no surface
NERFSTUDIO_DEPTH_UNIT = 1e-3  # nerfstudio's default depth_unit_scale_factor (millimetres)


class DepthFileError(NerflabError, ValueError):
    """A depth file that cannot be read or written; the message names the file."""


def depth_png_unit(z_max: float) -> float:
    """The unit of a 16-bit PNG holding depths up to ``z_max``: 1e-3 (millimetres) when they fit,
    else the smallest power of ten that fits."""
    if not math.isfinite(z_max) or z_max <= 0:
        return NERFSTUDIO_DEPTH_UNIT
    unit = NERFSTUDIO_DEPTH_UNIT
    while z_max / unit > DEPTH_PNG_MAX:
        unit *= 10.0
    return unit


def write_depth_png(path: str | Path, z_depth: np.ndarray, unit: float) -> None:
    """``z_depth [h, w]`` (0 = no surface) as a 16-bit greyscale PNG of ``round(z / unit)``.

    Raises:
        DepthFileError: a depth beyond ``65535 * unit`` or non-finite (it would wrap or be lost).
    """
    z = np.asarray(z_depth, np.float64)
    if z.ndim != 2:
        raise DepthFileError(f"{path}: depth must be [h, w], got shape {z.shape}")
    if (
        not np.isfinite(z).all()
        or z.min(initial=0) < 0
        or z.max(initial=0) / unit > DEPTH_PNG_MAX + 0.5
    ):
        raise DepthFileError(
            f"{path}: depths in [{z.min():.4g}, {z.max():.4g}] do not fit a 16-bit PNG in units of "
            f"{unit}"
        )
    q = np.round(z / unit).astype(np.uint16)
    Image.fromarray(q).save(Path(path), format="PNG")


def read_depth(path: str | Path, unit: float = NERFSTUDIO_DEPTH_UNIT) -> np.ndarray:
    """``[h, w]`` float32 z-depth in scene units from a ``.npy`` (as it is) or a 16-bit PNG (times
    ``unit``)."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path).astype(np.float32)
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, ValueError) as e:
        raise DepthFileError(f"{path}: cannot read depth: {e}") from e
    if a.ndim != 2:
        raise DepthFileError(f"{path}: a depth PNG must be single-channel, got shape {a.shape}")
    return (a.astype(np.float64) * unit).astype(np.float32)


def exact_depth_path(frame: dict) -> str | None:
    """The frame's float ``.npy`` z-depth (scene units, exact): ``depth_npy_path``, else a ``.npy``
    ``depth_file_path``; None for none or a PNG depth only."""
    for key in ("depth_npy_path", "depth_file_path"):
        p = frame.get(key)
        if isinstance(p, str) and p.lower().endswith(".npy"):
            return p
    return None


def read_frame_depth(root: str | Path, frame: dict, transforms: dict) -> np.ndarray | None:
    """``[h, w]`` z-depth of one transforms.json ``frame`` of the dataset at ``root`` in scene
    units: the exact ``.npy`` where the frame names one, else its depth PNG in the dataset's
    ``depth_unit_scale_factor``; None when the frame has no depth file on disk."""
    root = Path(root)
    name = exact_depth_path(frame) or frame.get("depth_file_path")
    if not isinstance(name, str) or not (root / name).is_file():
        return None
    return read_depth(
        root / name, float(transforms.get("depth_unit_scale_factor", NERFSTUDIO_DEPTH_UNIT))
    )


def write_depth_pngs(root: str | Path, frames: list[dict]) -> float:
    """Write every frame's ``depth_file_path`` PNG from its exact ``depth_npy_path`` in one unit
    that fits the deepest view (:func:`depth_png_unit`); returns that unit
    (``depth_unit_scale_factor``)."""
    root = Path(root)
    depths = [np.load(root / f["depth_npy_path"]) for f in frames]
    unit = depth_png_unit(max((float(z.max(initial=0.0)) for z in depths), default=0.0))
    for f, z in zip(frames, depths):
        write_depth_png(root / f["depth_file_path"], z, unit)
    return unit
