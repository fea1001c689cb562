"""Rays of a camera, and a model rendered along them in chunks (any model that takes a RayBatch).

Frames: ``pose`` is an OpenGL ``world_from_cam`` ``[4, 4]``; rays are world rays with unit
directions; depths are ``ray_t`` (along the unit ray, world units), not ``z_depth``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from nerf.types import RayBatch
from pipeline.core.conventions import Pinhole, pixel_rays_opengl


@torch.no_grad()
def render_image_rays(
    model: nn.Module, origins: Tensor, dirs: Tensor, chunk: int, autocast: Callable | None = None
) -> dict[str, Tensor]:
    """Render ``[h, w, 3]`` ray grids in chunks.

    Returns rgb ``[h, w, 3]``, opacity and ``ray_t`` depth ``[h, w]``.
    """
    h, w, _ = origins.shape
    o, d = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    rgb, acc, depth = [], [], []
    for i in range(0, o.shape[0], chunk):
        batch = RayBatch(o[i : i + chunk], d[i : i + chunk])
        if autocast is not None:
            with autocast():
                r = model(batch, train=False)
        else:
            r = model(batch, train=False)
        rgb.append(r.fine.rgb.float())
        acc.append(r.fine.opacity.float())
        depth.append(r.fine.depth.float())
    return {
        "rgb": torch.cat(rgb).reshape(h, w, 3),
        "opacity": torch.cat(acc).reshape(h, w),
        "depth": torch.cat(depth).reshape(h, w),
    }


def view_rays(pose: np.ndarray, cam: Pinhole) -> tuple[Tensor, Tensor]:
    """World rays ``(origins, dirs)``, ``[h, w, 3]`` float32 each (unit directions), through the
    pixel centres."""
    r = pixel_rays_opengl(pose, cam)
    return torch.from_numpy(r.origins.astype(np.float32)), torch.from_numpy(
        r.directions.astype(np.float32)
    )


def render_view(
    model: nn.Module, pose: np.ndarray, cam: Pinhole, chunk: int, autocast: Callable | None = None
) -> dict[str, Tensor]:
    """Render one camera: ``pose`` ``[4, 4]`` OpenGL ``world_from_cam``, ``cam`` its intrinsics.

    Returns (on the CPU) rgb ``[h, w, 3]`` linear, composited over the model's background, opacity
    ``[h, w]`` and ``ray_t`` depth ``[h, w]`` (along unit rays, world units).
    """
    o, d = view_rays(pose, cam)
    dev = model.background.device
    out = render_image_rays(model, o.to(dev), d.to(dev), chunk, autocast)
    return {k: v.cpu() for k, v in out.items()}
