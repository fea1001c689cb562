"""The types every part of the nerf package shares: the scene box and ray batches.

Frames: a :class:`SceneBox` is in world units; :meth:`SceneBox.scale` maps it isotropically into
``[-1, 1]^3`` (the *normalised* frame fields live in). Rays are world rays ``o + t d`` with unit
``d``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor


def box_side(lo, hi) -> float:
    """The longest side of the axis-aligned box ``[lo, hi]`` (any sequences or arrays of 3)."""
    return float(max(float(h) - float(a) for a, h in zip(lo, hi)))


@dataclass(frozen=True)
class SceneBox:
    """Axis-aligned scene box in world units and its map to ``[-1, 1]^3``."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def centre(self) -> Tensor:
        return (
            torch.tensor(self.lo, dtype=torch.float64) + torch.tensor(self.hi, dtype=torch.float64)
        ) / 2

    @property
    def scale(self) -> float:
        """Half of the largest side: dividing by it maps the box into [-1, 1]^3 (isotropically)."""
        return box_side(self.lo, self.hi) / 2

    def padded(self, frac: float) -> "SceneBox":
        pad = [frac * (h - a) for a, h in zip(self.lo, self.hi)]
        return SceneBox(
            tuple(a - p for a, p in zip(self.lo, pad)), tuple(h + p for h, p in zip(self.hi, pad))
        )


class RayBatch(NamedTuple):
    """World rays; ``radii`` (when known) is each ray's pixel footprint: the radius of the cone
    through its pixel per unit ``ray_t`` (mip-NeRF's ``2 / sqrt(12)`` times the pixel spacing on
    the unit-ray sphere, :func:`nerf.components.rays.pixel_radii`), so the footprint at ``ray_t``
    is ``ray_t * radii`` in the same units as ``ray_t`` (world or normalised alike)."""

    origins: Tensor  # [n, 3] world
    dirs: Tensor  # [n, 3] world, unit
    radii: Tensor | None = None  # [n] cone radius per unit ray_t; None: points, not footprints
    # training rays with a known end (nerf.data.sparse_depth): the distance along dirs where each
    # ray meets a surface and its uncertainty, world units; NaN or None: no depth known
    depth: Tensor | None = None  # [n]
    depth_std: Tensor | None = None  # [n]
