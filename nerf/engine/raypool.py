"""The training pool: every pixel of the training views as a ray, drawn in random batches.

One group per scale of the training split (:meth:`nerf.data.loader.SceneData.at_all_scales`).
A batch draws each ray's group with probability proportional to ``pixels * lossmult`` and then a
pixel uniformly within it, so the expected loss is mip-NeRF's ``lossmult``-weighted mean without a
weight in the loss (the scales of a mip-NeRF multi-scale split count equally). A pool of one group
draws exactly as ``torch.randint`` over the whole pool did, so single-scale runs are unchanged.

The depth pool: the rays of :mod:`nerf.data.sparse_depth` (a training view's ray through an SfM
point it saw, with the point's distance), drawn uniformly beside each batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from nerf.components.rays import pixel_radii
from nerf.data.loader import Views, ray_pool
from nerf.data.sparse_depth import SparseDepth
from nerf.types import RayBatch


@dataclass(frozen=True)
class RayPool:
    origins: Tensor  # [n, 3] world
    dirs: Tensor  # [n, 3] world, unit
    rgb: Tensor  # [n, 3] linear targets
    radii: Tensor  # [n] cone radius per unit ray_t (nerf.components.rays.pixel_radii)
    sizes: tuple[int, ...]  # rays of each group, in pool order
    weights: tuple[float, ...]  # lossmult of each group

    def to(self, device: torch.device) -> "RayPool":
        return RayPool(
            self.origins.to(device),
            self.dirs.to(device),
            self.rgb.to(device),
            self.radii.to(device),
            self.sizes,
            self.weights,
        )

    def draw(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n]`` pool indices of a random batch (module docstring)."""
        device = self.origins.device
        if len(self.sizes) == 1:
            return torch.randint(0, self.sizes[0], (n,), generator=generator, device=device)
        sizes = torch.tensor(self.sizes, dtype=torch.float64, device=device)
        p = sizes * torch.tensor(self.weights, dtype=torch.float64, device=device)
        g = torch.multinomial(p, n, replacement=True, generator=generator)  # [n] group of each
        first = torch.cumsum(sizes, 0) - sizes  # [G] each group's first index
        u = torch.rand(n, generator=generator, device=device, dtype=torch.float64)
        return (first[g] + torch.floor(u * sizes[g]).clamp(max=sizes[g] - 1)).long()


def view_radii(views: Views) -> Tensor:
    """``[n_pixels]`` cone radii of every pixel of a split, in :func:`ray_pool`'s order."""
    if not len(views):
        return torch.zeros(0)
    return torch.from_numpy(np.concatenate([pixel_radii(c).reshape(-1) for c in views.cams]))


def build_pool(groups: list[Views]) -> RayPool:
    """The pool of a split's scale groups (finest first); empty groups are left out."""
    groups = [v for v in groups if len(v)]
    parts = [ray_pool(v) for v in groups]
    return RayPool(
        torch.cat([p[0] for p in parts]),
        torch.cat([p[1] for p in parts]),
        torch.cat([p[2] for p in parts]),
        torch.cat([view_radii(v) for v in groups]).float(),
        tuple(int(p[0].shape[0]) for p in parts),
        tuple(float(v.lossmult) for v in groups),
    )


@dataclass(frozen=True)
class DepthPool:
    """Training rays with a known end (:mod:`nerf.data.sparse_depth`), drawn uniformly."""

    origins: Tensor  # [m, 3] world
    dirs: Tensor  # [m, 3] world, unit
    depth: Tensor  # [m] world units along dirs
    std: Tensor  # [m] world units
    radii: Tensor | None  # [m] cone radius per unit ray_t (its view's median pixel radius);
    # None: rays as points, like colour rays without footprints

    def to(self, device: torch.device) -> "DepthPool":
        fields = (self.origins, self.dirs, self.depth, self.std, self.radii)
        return DepthPool(*(None if x is None else x.to(device) for x in fields))

    def batch(self, n: int, generator: torch.Generator) -> RayBatch:
        """``n`` rays drawn with replacement, as a :class:`~nerf.types.RayBatch` with depths."""
        i = torch.randint(0, len(self.depth), (n,), generator=generator, device=self.depth.device)
        radii = None if self.radii is None else self.radii[i]
        return RayBatch(self.origins[i], self.dirs[i], radii, self.depth[i], self.std[i])


def build_depth_pool(
    sd: SparseDepth, views: Views | None = None, keep: np.ndarray | None = None
) -> DepthPool | None:
    """The :class:`DepthPool` of a split's sparse depth: with ``views`` (the split's) each ray gets
    its view's median pixel radius, without them none; ``keep`` ``[m]`` bool selects rays (None when
    it keeps none)."""
    keep = np.ones(len(sd.depth), bool) if keep is None else keep
    if not keep.any():
        return None
    radii = None
    if views is not None:
        median = np.array([float(np.median(pixel_radii(c))) for c in views.cams], np.float32)
        radii = torch.from_numpy(median[sd.view[keep]])
    o, d, t, s = (torch.from_numpy(x[keep]) for x in (sd.origins, sd.dirs, sd.depth, sd.std))
    return DepthPool(o, d, t, s, radii)
