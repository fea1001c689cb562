"""Colour encodings on tensors (differentiable), for losses measured the way images are looked at.

Notation: ``x`` linear RGB (what the volume rendering composites), ``y`` its IEC 61966-2-1 sRGB
encoding (what an 8-bit image stores and what the eval stage's PSNR compares,
:mod:`pipeline.core.imageio`)::

    y = 12.92 x                      x <= 0.0031308
        1.055 x^(1/2.4) - 0.055      otherwise

The curve's slope is 12.92 at 0 against 1.055 / 2.4 ~ 0.44 near 1, so a squared error in sRGB weighs
dark regions ~30x more than the same error in linear RGB (why the hash-grid presets take their loss
in sRGB: docs/decisions.md#nerf-loss-in-srgb). Entry points: :func:`srgb_from_linear_tensor`,
:func:`opponent_from_rgb`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# linear value where the sRGB curve changes from its linear segment to the power law
SRGB_KNEE = 0.0031308


def srgb_from_linear_tensor(x: Tensor) -> Tensor:
    """``[..., 3]`` linear -> sRGB, the curve of the module docstring.

    Differentiable with finite gradients everywhere: the linear segment continues below 0 (no clamp
    that would cut the gradient of a value the appearance transform pushed negative) and the power
    law beyond 1.

    >>> srgb_from_linear_tensor(torch.tensor([0.0, 0.0031308, 0.18, 1.0]))
    tensor([0.0000, 0.0404, 0.4614, 1.0000])
    """
    power = 1.055 * x.clamp_min(SRGB_KNEE).pow(1.0 / 2.4) - 0.055
    return torch.where(x <= SRGB_KNEE, 12.92 * x, power)


# Orthonormal opponent basis of RGB: rows luminance (1, 1, 1) / sqrt 3 and two chroma axes
# orthogonal to it (red-green, yellow-blue). ``rgb @ OPPONENT.T`` is (Y, C1, C2); being orthonormal,
# squared errors summed over the three channels are the same in both bases, so only a reweighting
# changes a loss.
OPPONENT = (
    (1 / math.sqrt(3), 1 / math.sqrt(3), 1 / math.sqrt(3)),
    (1 / math.sqrt(2), -1 / math.sqrt(2), 0.0),
    (1 / math.sqrt(6), 1 / math.sqrt(6), -2 / math.sqrt(6)),
)


def opponent_from_rgb(x: Tensor) -> Tensor:
    """``[..., 3]`` RGB -> ``[..., 3]`` (Y, C1, C2) in the orthonormal :data:`OPPONENT` basis.

    >>> opponent_from_rgb(torch.tensor([1.0, 1.0, 1.0]))  # grey: luminance only
    tensor([1.7321, 0.0000, 0.0000])
    """
    return x @ torch.tensor(OPPONENT, dtype=x.dtype, device=x.device).T
