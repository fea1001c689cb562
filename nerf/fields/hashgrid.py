"""The fast field: a multi-resolution hash grid, tiny MLPs and spherical-harmonics colour.

Inputs are points in the normalised box (``[-1, 1]^3``; a contracted model passes grid
coordinates) and unit directions; ``sigma`` is a density per normalised unit (1/length).

Footprints (``std`` ``[n]``, optional everywhere): each sample's per-axis footprint standard
deviation in the same units as ``x``; with it the hash levels finer than the footprint are
down-weighted (:func:`nerf.components.encodings.level_weights`), without it every sample is a point.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nerf.components.colour import OPPONENT
from nerf.components.encodings import HashGrid, level_weights, sh_band_window, sh_encode
from nerf.components.tinymlp import mlp
from nerf.components.volume import trunc_exp
from nerf.config import HashGridFieldConfig
from nerf.fields.mlp import FieldOutput


class FastField(nn.Module):
    """Hash grid -> tiny density MLP (+ geometry features) -> colour MLP with SH directions."""

    def __init__(self, cfg: HashGridFieldConfig, use_kernel: bool = True):
        super().__init__()
        self.cfg = cfg
        # positional_encoding = False (the ablation's "no encoding"): raw coordinates into the MLP.
        self.grid = (
            HashGrid(
                cfg.levels,
                cfg.features_per_level,
                cfg.log2_table_size,
                cfg.base_resolution,
                cfg.finest_resolution,
                use_kernel=use_kernel,
            )
            if cfg.positional_encoding
            else None
        )
        h = cfg.hidden_width
        self.geo_dim = 15
        n_in = self.grid.n_out if self.grid is not None else 3
        self.density_net = nn.Sequential(
            nn.Linear(n_in, h), nn.ReLU(), nn.Linear(h, 1 + self.geo_dim)
        )
        residual = cfg.view_dependence and cfg.color_model == "residual"
        d_in = self.geo_dim + (cfg.sh_degree**2 if cfg.view_dependence and not residual else 0)
        self.color_net = nn.Sequential(
            nn.Linear(d_in, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 3)
        )
        self.residual_net = None
        if residual:  # [features, SH(d)] -> a correction of the colour logits, zero at the start
            self.residual_net = nn.Sequential(
                nn.Linear(self.geo_dim + cfg.sh_degree**2, h), nn.ReLU(), nn.Linear(h, 3)
            )
            nn.init.zeros_(self.residual_net[-1].weight)
            nn.init.zeros_(self.residual_net[-1].bias)

        # opponent: the last layer has one row per opponent channel
        # (nerf.components.colour.OPPONENT), rotated to RGB logits, so Adam scales the chroma rows'
        # updates by their own gradients' statistics instead of the luminance residual that
        # dominates each RGB row
        if cfg.color_basis == "opponent":
            self.register_buffer("opponent_to_rgb", torch.tensor(OPPONENT), persistent=False)
        else:
            self.opponent_to_rgb = None

        # the SH bands' weights, saved with the weights (rendering uses the last)
        if cfg.dir_warmup_steps > 0:
            self.register_buffer("sh_window", sh_band_window(cfg.sh_degree, 0.0))
        else:
            self.sh_window = None

    def set_warmup_step(self, step: int) -> None:
        """Fade the direction's SH bands in (``HashGridFieldConfig.dir_warmup_steps``)."""
        if self.sh_window is not None:
            self.sh_window.copy_(
                sh_band_window(self.cfg.sh_degree, step / self.cfg.dir_warmup_steps)
            )

    def _sh(self, d: Tensor, dtype: torch.dtype) -> Tensor:
        sh = sh_encode(d, self.cfg.sh_degree)
        if self.sh_window is not None:
            sh = sh * self.sh_window
        return sh.to(dtype)

    def _trunk(self, x: Tensor, std: Tensor | None = None) -> Tensor:
        if self.grid is None:
            return mlp(self.density_net, x)
        feats = self.grid(x)  # [n, L * F], level-major
        if std is not None:
            n, lf = feats.shape
            w = level_weights(std.to(torch.float32), self.grid.resolutions)  # [n, L]
            feats = (feats.view(n, -1, lf // w.shape[1]) * w[..., None].to(feats.dtype)).view(n, lf)
        return mlp(self.density_net, feats)

    def density(self, x: Tensor, std: Tensor | None = None) -> Tensor:
        """``[n, 3] -> [n]`` density (per normalised unit length)."""
        return trunc_exp(self._trunk(x, std)[:, 0].float())

    def trunk(self, x: Tensor, std: Tensor | None = None) -> Tensor:
        """``[n, 3] -> [n, 1 + geo_dim]``: the density logit and the geometry features (see
        :meth:`colour`)."""
        return self._trunk(x, std)

    def forward(self, x: Tensor, d: Tensor, std: Tensor | None = None) -> FieldOutput:
        h = self._trunk(x, std)
        return FieldOutput(self.colour(h, d), trunc_exp(h[:, :1].float()))

    def colour(self, h: Tensor, d: Tensor) -> Tensor:
        """``[n, 3]`` colour in [0, 1] from :meth:`trunk`'s ``h [n, 1 + geo_dim]`` and directions
        ``d [n, 3]``."""
        geo = h[:, 1:]
        if self.residual_net is not None:
            logits = mlp(self.color_net, geo) + mlp(
                self.residual_net, torch.cat([geo, self._sh(d, geo.dtype)], -1)
            )
        elif self.cfg.view_dependence:
            logits = mlp(self.color_net, torch.cat([geo, self._sh(d, geo.dtype)], -1))
        else:
            logits = mlp(self.color_net, geo)
        logits = logits.float()
        if self.opponent_to_rgb is not None:
            logits = logits @ self.opponent_to_rgb  # [n, 3] (Y, C1, C2) -> [n, 3] RGB logits
        return torch.sigmoid(logits)
