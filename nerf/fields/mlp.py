"""Radiance fields: callables ``(x, d) -> (rgb, sigma)``.

Coordinates: ``x`` is a position in the *normalised scene box* (the padded AABB mapped to
``[-1, 1]^3``, see :mod:`nerf.models.vanilla`), ``d`` a unit view direction in world axes.
``sigma`` is a density per normalised unit length.

The paper's field (Sec. 5.1, Fig. 7; Eq. 4):
    gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p))
applied per coordinate, with L = 10 for x and L = 4 for d. The raw ``p`` is included as in the
reference implementation (the paper's Eq. 4 omits it), giving 3 + 3*2*10 = 63 inputs for x and
27 for d. An 8-layer, 256-wide ReLU MLP with gamma(x) concatenated again to the output of the
4th layer (the "skip" into the 5th) outputs sigma and a 256-d feature; the feature and gamma(d)
go through one 128-unit ReLU layer to a sigmoid RGB.

Density activation: softplus by default (as mip-NeRF), the paper's ReLU as
``density_activation = "relu"`` (docs/decisions.md#nerf-softplus-density).
``encoding = "ipe"``: mip-NeRF's integrated positional encoding (Barron et al. 2021, Eq. 14) of a
Gaussian of mean ``mu`` and diagonal variance ``v`` (:mod:`nerf.components.frustum`):
    gamma(mu, v) = (mu, sin(f_l mu) exp(-f_l^2 v / 2), cos(f_l mu) exp(-f_l^2 v / 2), ...)
with the same ``f_l = 2^l pi`` and layout as gamma(p), so it is gamma(mu) at ``v = 0`` and the
layer shapes do not depend on the encoding. ``forward(x, d, var)`` takes it; ``var = None`` (a
point, as mesh export and the viewer ask) is the plain gamma(x).
Entry points: :func:`make_field`, :class:`NerfMLP`, :func:`positional_encoding`,
:func:`integrated_positional_encoding`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerf.config import MlpFieldConfig
from pipeline.core.errors import ConfigError


class FieldOutput(NamedTuple):
    rgb: Tensor  # [..., 3] in [0, 1], linear
    sigma: Tensor  # [..., 1] >= 0


def positional_encoding(p: Tensor, n_freqs: int, include_input: bool = True) -> Tensor:
    """gamma(p) of Eq. 4 with frequencies ``2^k pi``, ``k = 0..n_freqs-1``.

    Args:
        p: ``[..., D]``.
    Returns:
        ``[..., D * (include_input + 2 n_freqs)]`` ordered
        ``(p, sin(f_0 p), cos(f_0 p), sin(f_1 p), ...)`` with all D coordinates per sin/cos block.
    """
    if n_freqs == 0:
        return p if include_input else p[..., :0]
    ang = p[..., None, :] * _frequencies(n_freqs, p)[:, None]  # [..., L, D]
    enc = torch.stack([torch.sin(ang), torch.cos(ang)], -2).flatten(-3)  # [..., L * 2 * D]
    return torch.cat([p, enc], -1) if include_input else enc


def _frequencies(n_freqs: int, like: Tensor) -> Tensor:
    """``[L]`` the frequencies ``f_l = 2^l pi`` of gamma, in ``like``'s dtype and device."""
    return (2.0 ** torch.arange(n_freqs, device=like.device, dtype=like.dtype)) * math.pi


def integrated_positional_encoding(
    mean: Tensor, var_diag: Tensor, n_freqs: int, include_input: bool = True
) -> Tensor:
    """mip-NeRF's IPE (Eq. 14): the expected gamma of a Gaussian with a diagonal covariance.

    ``E[sin(f x)] = sin(f mu) exp(-f^2 v / 2)`` for ``x ~ N(mu, v)`` (and cos alike), with the
    frequencies and layout of :func:`positional_encoding`; the identity part is ``mean``.
    Frequencies much finer than the Gaussian's width fade to 0 instead of aliasing.

    Args:
        mean: ``[..., D]`` the Gaussians' means.
        var_diag: ``[..., D]`` their variances per coordinate (clamped at 0).
    Returns:
        ``[..., D * (include_input + 2 n_freqs)]``, equal to ``positional_encoding(mean)`` where
        ``var_diag = 0``; the features are bounded by 1 in magnitude for any variance.
    """
    if n_freqs == 0:
        return mean if include_input else mean[..., :0]
    f = _frequencies(n_freqs, mean)[:, None]  # [L, 1]
    ang = mean[..., None, :] * f  # [..., L, D]
    fade = torch.exp(-0.5 * var_diag.clamp_min(0.0)[..., None, :] * f**2)  # [..., L, D] in [0, 1]
    enc = torch.stack([torch.sin(ang) * fade, torch.cos(ang) * fade], -2).flatten(-3)
    return torch.cat([mean, enc], -1) if include_input else enc  # [..., D * (1 + 2 L)]


def _to_compute_dtype(x: Tensor) -> Tensor:
    """Cast an input once to the autocast dtype (instead of once per layer that reads it)."""
    if torch.is_autocast_enabled(x.device.type):
        return x.to(torch.get_autocast_dtype(x.device.type))
    return x


def encoded_size(dim: int, n_freqs: int, include_input: bool) -> int:
    return dim * (int(include_input) + 2 * n_freqs)


class NerfMLP(nn.Module):
    """The paper's MLP field. ``forward(x, d, var=None) -> FieldOutput``.

    ``integrates_frustums`` (``encoding = "ipe"``) asks the model for each sample's frustum
    Gaussian: ``x`` its mean, ``var`` its diagonal variance (:mod:`nerf.models.vanilla`).
    """

    def __init__(self, cfg: MlpFieldConfig):
        super().__init__()
        if cfg.encoding == "ipe" and not cfg.positional_encoding:
            raise ConfigError(
                "field.encoding = 'ipe' integrates the positional encoding, which "
                "field.positional_encoding = False switches off: choose one of them"
            )
        self.cfg = cfg
        self.integrates_frustums = cfg.encoding == "ipe"
        if cfg.positional_encoding:
            self.x_dim = encoded_size(3, cfg.pos_freqs, cfg.include_input)
            self.d_dim = (
                encoded_size(3, cfg.dir_freqs, cfg.include_input) if cfg.view_dependence else 0
            )
        else:
            self.x_dim = 3
            self.d_dim = 3 if cfg.view_dependence else 0
        layers = []
        in_dim = self.x_dim
        for i in range(cfg.depth):
            layers.append(nn.Linear(in_dim, cfg.width))
            in_dim = cfg.width + (self.x_dim if i in cfg.skips else 0)
        self.trunk = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(in_dim, 1)
        self.feature = nn.Linear(in_dim, cfg.width)
        self.color_hidden = nn.Linear(cfg.width + self.d_dim, cfg.color_width)
        self.color_out = nn.Linear(cfg.color_width, 3)

    def encode_x(self, x: Tensor, var: Tensor | None = None) -> Tensor:
        """gamma(x), or with ``var`` and ``encoding = "ipe"`` the IPE of ``N(x, diag(var))``."""
        c = self.cfg
        if not c.positional_encoding:
            return x
        if var is not None and self.integrates_frustums:
            return integrated_positional_encoding(x, var, c.pos_freqs, c.include_input)
        return positional_encoding(x, c.pos_freqs, c.include_input)

    def encode_d(self, d: Tensor) -> Tensor:
        c = self.cfg
        return positional_encoding(d, c.dir_freqs, c.include_input) if c.positional_encoding else d

    def forward(self, x: Tensor, d: Tensor, var: Tensor | None = None) -> FieldOutput:
        """x: ``[..., 3]`` normalised positions (the frustums' means with ``var``); d: ``[..., 3]``
        unit directions; var: ``[..., 3]`` the frustums' diagonal variances (normalised units
        squared), read by ``encoding = "ipe"`` only; None: points (plain gamma(x))."""
        ex = _to_compute_dtype(self.encode_x(x, var))
        h = ex
        skip = False
        for i, layer in enumerate(self.trunk):
            if skip:
                # The layer sees [h, gamma(x)]; multiplying the two halves of its weight separately
                # computes the same thing without materialising the concatenation.
                w = layer.weight
                h = F.linear(h, w[:, : self.cfg.width]) + F.linear(
                    ex, w[:, self.cfg.width :], layer.bias
                )
            else:
                h = layer(h)
            h = torch.relu_(h)
            skip = i in self.cfg.skips
        if skip:  # a skip after the last trunk layer feeds the heads
            h = torch.cat([h, ex], -1)
        raw_sigma = self.sigma_head(h)
        if self.cfg.density_activation == "relu":
            sigma = torch.relu(raw_sigma)
        else:
            sigma = nn.functional.softplus(raw_sigma - 1.0)  # shifted so an untrained field is thin
        feat = self.feature(h)
        if self.cfg.view_dependence:
            feat = torch.cat([feat, _to_compute_dtype(self.encode_d(d)).to(feat.dtype)], -1)
        rgb = torch.sigmoid(self.color_out(torch.relu_(self.color_hidden(feat))))
        return FieldOutput(rgb.float(), sigma.float())


def make_field(cfg: MlpFieldConfig) -> nn.Module:
    """The paper's MLP field of ``cfg``.

    The hash-grid field is built by :class:`nerf.models.fast.FastModel`.
    """
    if not isinstance(cfg, MlpFieldConfig):
        raise TypeError(f"make_field builds the MLP field; got a {type(cfg).__name__}")
    return NerfMLP(cfg)
