"""Per-image appearance: an affine colour transform per training image, and the data test for it.

Notation: ``c`` a rendered linear colour ``[3]`` (composited over the background), image ``i`` of
the training split; its transform is ``c_i = (I + M_i) c + b_i`` with ``M_i`` ``[3, 3]`` and ``b_i``
``[3]``, both zero at the start (identity). The transforms are centred: ``M_i = D_i - mean_j D_j``
and ``b_i = e_i - mean_j e_j`` of the parameters ``D, e``, so their mean is exactly identity -- the
gauge is fixed: a colour shift shared by every image is the field's, not the transforms', and the
field holds the images' mean appearance. Novel views have no transform: they render with identity,
which is that mean. The loss adds ``lambda * mean_i (||M_i||_F^2 + ||b_i||^2)``, which pulls each
transform towards identity (it explains only what the field cannot).

This models what a camera does to the whole frame: exposure (a gain, diagonal ``M``), white balance
(per-channel gains), a black level (``b``), in linear space where they act. The transforms are kept
outside the model (the trainer owns them, the checkpoint holds them as ``appearance``), so
rendering, evaluation and every run without them are unchanged.

The data test (:func:`neighbour_colour_disagreement`): the log mean colour of each training view is
compared with that of the view whose optical axis is nearest; nearby views show mostly the same
content, so a per-image gain shows as a disagreement in luminance (the mean over channels) and a
white-balance drift as one in chromaticity (log colour minus its channel mean). The statistics are
the medians over views.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn


class AppearanceTransforms(nn.Module):
    """``n_images`` affine colour transforms ``(I + M_i) c + b_i`` (module docstring).

    Identity at the start.
    """

    def __init__(self, n_images: int):
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n_images, 3, 3))  # M_i
        self.bias = nn.Parameter(torch.zeros(n_images, 3))  # b_i

    def forward(self, rgb: Tensor, image_ids: Tensor) -> Tensor:
        """``rgb [n, 3]`` of rays from images ``image_ids [n]`` (long) -> ``[n, 3]`` transformed."""
        delta, bias = self.centred()
        m = delta[image_ids]  # [n, 3, 3]
        return rgb + torch.einsum("nij,nj->ni", m, rgb) + bias[image_ids]

    def centred(self) -> tuple[Tensor, Tensor]:
        """``(M [n_images, 3, 3], b [n_images, 3])``: the parameters minus their mean."""
        return self.delta - self.delta.mean(0, keepdim=True), self.bias - self.bias.mean(
            0, keepdim=True
        )

    def regulariser(self) -> Tensor:
        """``mean_i (||M_i||_F^2 + ||b_i||^2)``: zero at identity."""
        delta, bias = self.centred()
        return (delta.square().sum((1, 2)) + bias.square().sum(1)).mean()


class ColourDisagreement(NamedTuple):
    luminance: float  # median over views of |log mean luminance - that of the nearest view|
    chroma: float  # median over views of the largest per-channel |log chromaticity difference|
    nearest_deg: float  # median angle between a view's optical axis and its nearest neighbour's


def neighbour_colour_disagreement(
    images: np.ndarray, poses: np.ndarray, alphas: np.ndarray | None = None
) -> ColourDisagreement:
    """How much the colour statistics of neighbouring views disagree (module docstring).

    Args:
        images: ``[n, h, w, 3]`` linear.
        poses: ``[n, 4, 4]`` OpenGL ``world_from_cam`` (the optical axis is ``-z``).
        alphas: ``[n, h, w]`` or None; with them only pixels of alpha > 0.5 count.
    """
    n = len(images)
    if n < 2:
        return ColourDisagreement(0.0, 0.0, 0.0)
    w = (
        (alphas > 0.5)[..., None].astype(np.float64)
        if alphas is not None
        else np.ones(images.shape[:3] + (1,))
    )
    mean = (images.astype(np.float64) * w).sum((1, 2)) / np.maximum(w.sum((1, 2)), 1.0)  # [n, 3]
    log_c = np.log(np.maximum(mean, 1e-6))
    lum = np.log(np.maximum(mean.mean(1), 1e-6))  # [n]
    chroma = log_c - log_c.mean(1, keepdims=True)  # [n, 3]
    axes = -poses[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    cos = axes @ axes.T
    np.fill_diagonal(cos, -np.inf)
    j = cos.argmax(1)
    ang = np.degrees(np.arccos(np.clip(cos[np.arange(n), j], -1.0, 1.0)))
    return ColourDisagreement(
        float(np.median(np.abs(lum - lum[j]))),
        float(np.median(np.abs(chroma - chroma[j]).max(1))),
        float(np.median(ang)),
    )
