"""A learned environment at infinity: the colour seen along direction ``d`` where the volume lets
light through, as a texture of the direction.

Notation: ``d = (d_x, d_y, d_z)`` a unit world direction, world up ``+Z`` (the frame of synth and of
the pose stage's output, :mod:`pipeline.core.conventions`); longitude ``phi = atan2(d_y, d_x)`` in
``[-pi, pi]``, latitude ``theta = asin(d_z)`` in ``[-pi/2, pi/2]``. The texture is equirectangular
(lat-long): column ``c = (phi + pi) / (2 pi) W``, row ``r = (pi/2 - theta) / pi H`` (texel centres
at ``+ 0.5``); longitude wraps around (the texture is padded circularly before it is sampled),
latitude clamps at the poles. A data set's up that is not ``+Z`` only moves the poles: any direction
is still one texel.

:class:`EnvironmentTexture` sums ``L`` such textures from ``8 x 16`` texels up, each level doubling
both sides (a direction pyramid: the coarse levels learn from every ray at once, the fine ones add
the detail where rays landed), and squashes the sum with a sigmoid. Unlike
:class:`nerf.models.fast.BackgroundModel` (an MLP of the direction's spherical harmonics up to
degree 4: a smooth sky), a texture resolves a detailed environment (clouds, a skyline) with no
sample along the ray: the far scene costs nothing to march.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerf.components.encodings import sh_encode

BASE_ROWS = 8  # rows of the coarsest level (columns: twice as many)


class EnvironmentTexture(nn.Module):
    """Direction -> RGB in ``(0, 1)`` through a lat-long texture pyramid (module docstring)."""

    def __init__(self, levels: int = 5):
        super().__init__()
        self.levels = nn.ParameterList(
            nn.Parameter(torch.zeros(1, 3, BASE_ROWS << k, 2 * BASE_ROWS << k))
            for k in range(levels)
        )

    def forward(self, d: Tensor) -> Tensor:
        """``d [n, 3]`` (unit) -> ``[n, 3]`` linear RGB."""
        d = d.float()
        phi = torch.atan2(d[:, 1], d[:, 0])  # [n]
        theta = torch.asin(d[:, 2].clamp(-1.0, 1.0))  # [n]
        logit = torch.zeros(d.shape[0], 3, device=d.device)
        for tex in self.levels:
            h, w = tex.shape[-2:]
            # column in texel units, texel centres at integers
            c = (phi + math.pi) / (2 * math.pi) * w - 0.5
            r = (0.5 * math.pi - theta) / math.pi * h - 0.5
            padded = F.pad(tex, (1, 1, 0, 0), mode="circular")  # [1, 3, h, w + 2]: longitude wraps
            # grid_sample's [-1, 1] (align_corners=False)
            gx = (2.0 * (c + 1.0) + 1.0) / (w + 2) - 1.0
            gy = (2.0 * r + 1.0) / h - 1.0
            grid = torch.stack([gx, gy], -1)[None, :, None, :]  # [1, n, 1, 2]
            s = F.grid_sample(
                padded, grid, mode="bilinear", padding_mode="border", align_corners=False
            )
            logit = logit + s[0, :, :, 0].t()  # [n, 3]
        return torch.sigmoid(logit)


class BackgroundModel(nn.Module):
    """Colour of the environment seen along a direction (for scenes whose background is visible)."""

    def __init__(self, width: int = 32, sh_degree: int = 4):
        super().__init__()
        self.sh_degree = sh_degree
        self.net = nn.Sequential(nn.Linear(sh_degree**2, width), nn.ReLU(), nn.Linear(width, 3))

    def forward(self, d: Tensor) -> Tensor:
        return torch.sigmoid(self.net(sh_encode(d, self.sh_degree)).float())
