"""Rays of a camera, and a model rendered along them in chunks (any model that takes a RayBatch).

Frames: ``pose`` is an OpenGL ``world_from_cam`` ``[4, 4]``; rays are world rays with unit
directions; depths are ``ray_t`` (along the unit ray, world units), not ``z_depth``.

Pixel footprints (mip-NeRF's cones, :func:`pixel_radii`): ``radius = 2 / sqrt(12) * delta`` where
``delta`` is the distance between the unit directions of horizontally adjacent pixels; a disc of
that radius has the per-axis variance of the pixel's box (``delta^2 / 12``). The footprint at
``ray_t`` has radius ``ray_t * radius``; it doubles when the image is downscaled by 2.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from nerf.types import RayBatch
from pipeline.core.conventions import Pinhole, pixel_directions_opengl, pixel_rays_opengl

RADIUS_PER_SPACING = 2.0 / np.sqrt(12.0)  # mip-NeRF's cone radius per pixel spacing


def pixel_radii(cam: Pinhole) -> np.ndarray:
    """``[h, w]`` cone radius per unit ``ray_t`` of every pixel (module docstring): from the unit
    directions through the pixel centres (distortion included), the spacing to the next pixel in
    the row (the last column repeats its neighbour's).

    >>> cam = Pinhole(100.0, 100.0, 1.0, 1.0, 2, 2)
    >>> bool(abs(pixel_radii(cam)[0, 0] - 0.01 * 2 / np.sqrt(12)) < 1e-5)
    True
    """
    d = pixel_directions_opengl(cam)  # [h, w, 3], z = -1
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    if cam.w == 1:  # one column: the focal length's pixel spacing at the centre
        return np.full((cam.h, 1), RADIUS_PER_SPACING / cam.fl_x, np.float32)
    gap = np.linalg.norm(d[:, 1:] - d[:, :-1], axis=-1)  # [h, w - 1]
    gap = np.concatenate([gap, gap[:, -1:]], 1)
    return (RADIUS_PER_SPACING * gap).astype(np.float32)


@torch.no_grad()
def render_image_rays(
    model: nn.Module,
    origins: Tensor,
    dirs: Tensor,
    chunk: int,
    autocast: Callable | None = None,
    radii: Tensor | None = None,
) -> dict[str, Tensor]:
    """Render ``[h, w, 3]`` ray grids in chunks (``radii`` ``[h, w]``: the pixels' cone radii,
    :func:`pixel_radii`; None renders points, not footprints).

    Returns rgb ``[h, w, 3]``, opacity and ``ray_t`` depth ``[h, w]``.
    """
    h, w, _ = origins.shape
    o, d = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    rad = radii.reshape(-1) if radii is not None else None
    rgb, acc, depth = [], [], []
    for i in range(0, o.shape[0], chunk):
        batch = RayBatch(
            o[i : i + chunk], d[i : i + chunk], rad[i : i + chunk] if rad is not None else None
        )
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
    radii = torch.from_numpy(pixel_radii(cam)).to(dev)
    out = render_image_rays(model, o.to(dev), d.to(dev), chunk, autocast, radii)
    return {k: v.cpu() for k, v in out.items()}
