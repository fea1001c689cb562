"""Input encodings for fast fields: a multi-resolution hash grid and spherical harmonics.

Hash grid (Mueller et al. 2022, "Instant NGP", Sec. 3): level ``l`` has resolution
``N_l = floor(N_min * b^l)`` with ``b = exp((ln N_max - ln N_min) / (L - 1))``; a point's feature at
level ``l`` is the trilinear interpolation of the ``F``-dimensional entries stored at the 8 corners
of its cell. Corners index a table of ``T`` entries directly when ``(N_l + 1)^3 <= T`` and through
the spatial hash ``(x * 1) xor (y * 2654435761) xor (z * 805459861) mod T`` otherwise. Inputs are
positions in ``[-1, 1]^3`` (the normalised scene box); points outside are clamped onto the box
surface, so every index stays inside the table.

This module is the plain-PyTorch reference of the encoding (forward and backward through
autograd). The only fused version is the C++/OpenMP CPU kernel in
``nerf/kernels/csrc/hashgrid.cpp``, built and called by :mod:`nerf.kernels.extensions` and tested
against this reference; on any other device (a GPU included), or where the kernel cannot be built,
:class:`HashGrid` runs the reference.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from nerf.kernels import extensions as kernels

PRIMES = (1, 2654435761, 805459861)


def level_resolutions(levels: int, base: int, finest: int) -> list[int]:
    if levels == 1:
        return [int(base)]
    b = math.exp((math.log(finest) - math.log(base)) / (levels - 1))
    return [int(math.floor(base * b**i)) for i in range(levels)]


def level_weights(std: Tensor, resolutions: list[int]) -> Tensor:
    """``[m, L]`` Zip-NeRF's down-weighting of hash levels finer than a sample's footprint.

    ``std`` ``[m]`` is the footprint's per-axis standard deviation in the grid's input units
    (``[-1, 1]`` spans a level's ``N_l`` cells, so a cell is ``2 / N_l``); level ``l`` is weighted
    by ``erf(1 / sqrt(8 s^2))`` with ``s = std * N_l / 2`` the footprint in that level's cells: 1
    for a point (``std = 0``), 0.38 for a footprint of one cell, 0.04 for ten. The trilinear
    interpolation of a level much finer than the footprint averages to about zero over it, which
    is what this weight stands for (a cheap stand-in for integrating the level over the footprint).

    >>> level_weights(torch.tensor([0.0, 2 / 16]), [16]).squeeze(1)
    tensor([1.0000, 0.3829])
    """
    res = torch.tensor(resolutions, dtype=std.dtype, device=std.device)  # [L]
    cells = std[:, None] * res[None, :] * 0.5  # [m, L] footprint in each level's cells
    return torch.erf(1.0 / torch.clamp(math.sqrt(8.0) * cells, min=1e-12))


def corner_offsets(device) -> Tensor:
    """``[8, 3]`` int64 offsets of a cell's corners (bit k of the corner index is axis k)."""
    c = torch.arange(8, device=device)
    return torch.stack([(c >> k) & 1 for k in range(3)], -1)


def hash_indices(corners: Tensor, resolution: int, table_size: int) -> Tensor:
    """Table indices of integer grid corners ``[..., 3]``: dense if the level fits, else hashed."""
    if (resolution + 1) ** 3 <= table_size:
        r1 = resolution + 1
        return corners[..., 0] + r1 * (corners[..., 1] + r1 * corners[..., 2])
    h = corners[..., 0] * PRIMES[0]
    h = h ^ (corners[..., 1] * PRIMES[1])
    h = h ^ (corners[..., 2] * PRIMES[2])
    return h % table_size


def hash_encode_reference(x: Tensor, table: Tensor, resolutions: list[int]) -> Tensor:
    """Plain-PyTorch hash-grid encoding.

    Args:
        x: ``[n, 3]`` positions in ``[-1, 1]^3`` (clamped).
        table: ``[L, T, F]`` parameters.
    Returns:
        ``[n, L * F]`` features (level-major).
    """
    n_levels, t_size, _ = table.shape
    u = ((x.clamp(-1.0, 1.0) + 1.0) * 0.5).to(table.dtype)  # [n, 3] in [0, 1]
    offs = corner_offsets(x.device)
    feats = []
    for lvl, res in enumerate(resolutions):
        p = u * res
        p0 = torch.floor(p).clamp(0, res - 1)
        frac = p - p0  # [n, 3] in [0, 1]
        corners = p0.long()[:, None, :] + offs[None]  # [n, 8, 3]
        idx = hash_indices(corners, res, t_size)  # [n, 8]
        # [n, 8] trilinear weights
        w = torch.where(offs[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1)
        feats.append((table[lvl][idx] * w[..., None]).sum(1))  # [n, F]
    return torch.cat(feats, -1)


class HashGrid(nn.Module):
    """``[n, 3] -> [n, L * F]``: the fused CPU kernel for CPU inputs where it is built, else the
    reference."""

    def __init__(
        self,
        levels: int = 16,
        features: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        finest_resolution: int = 2048,
        init_scale: float = 1e-4,
        use_kernel: bool = True,
    ):
        super().__init__()
        self.resolutions = level_resolutions(levels, base_resolution, finest_resolution)
        self.table_size = 2**log2_table_size
        self.n_out = levels * features
        self.table = nn.Parameter(
            (torch.rand(levels, self.table_size, features) * 2 - 1) * init_scale
        )
        self.use_kernel = use_kernel

    def forward(self, x: Tensor) -> Tensor:
        if self.use_kernel:
            if kernels.available(x.device):
                return kernels.hash_encode(x, self.table, self.resolutions)
        return hash_encode_reference(x, self.table, self.resolutions)


def sh_encode(d: Tensor, degree: int) -> Tensor:
    """Real spherical harmonics of unit directions up to ``degree`` (1..4): ``[n, degree^2]``."""
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            1.0925484305920792 * xy,
            -1.0925484305920792 * yz,
            0.94617469575755997 * zz - 0.31539156525251999,
            -1.0925484305920792 * xz,
            0.54627421529603959 * (xx - yy),
        ]
    if degree > 3:
        out += [
            0.59004358992664352 * y * (-3.0 * xx + yy),
            2.8906114426405538 * xy * z,
            0.45704579946446572 * y * (1.0 - 5.0 * zz),
            0.3731763325901154 * z * (5.0 * zz - 3.0),
            0.45704579946446572 * x * (1.0 - 5.0 * zz),
            1.4453057213202769 * z * (xx - yy),
            0.59004358992664352 * x * (-xx + 3.0 * yy),
        ]
    return torch.stack(out, -1)


def sh_band_window(degree: int, progress: float) -> Tensor:
    """``[degree^2]`` weights of the SH coefficients for a coarse-to-fine warm-up of the direction.

    Band 0 (the constant) always has weight 1; band ``l >= 1`` has ``clip(a - (l - 1), 0, 1)`` with
    ``a = (degree - 1) * progress``: at ``progress = 0`` the colour cannot depend on the direction,
    the bands then fade in one after the other, and at ``progress = 1`` every band is whole (the
    windowed encoding of Park et al., Nerfies 2021, applied to SH bands).
    """
    a = (degree - 1) * min(max(progress, 0.0), 1.0)
    w = [1.0] + [
        min(max(a - (l - 1), 0.0), 1.0) for l in range(1, degree) for _ in range(2 * l + 1)
    ]
    return torch.tensor(w)
