"""The model a run config describes: the paper's MLP model or the fast hash-grid model.

The one place that maps a field config's type to a model class (the trainer builds with it, and
:func:`nerf.engine.rundir.load_run` rebuilds a trained run with it before loading its weights).
"""

from __future__ import annotations

from torch import nn

from nerf import config as C
from nerf.fields.mlp import make_field
from nerf.models.fast import FastModel
from nerf.models.vanilla import NerfModel
from nerf.types import SceneBox
from pipeline.core.errors import ConfigError


def make_model(cfg: C.RunConfig, box: SceneBox, background) -> nn.Module:
    """Paper MLP with coarse (+ fine, when hierarchical) networks, or the fast hash grid.

    ``background``: the fixed RGB behind the volume (a sequence of 3 floats). ``sampling.contraction``
    builds a contracted fast model only when it says ``"on"`` (the trainer resolves ``"auto"`` from the
    data first; an undecided ``"auto"`` builds the uncontracted model, as before the setting existed).
    """
    if isinstance(cfg.field, C.HashGridFieldConfig):
        return FastModel(
            cfg.field,
            cfg.sampling,
            box,
            tuple(background),
            cfg.data.background == "learned",
            contracted=cfg.sampling.contraction == "on",
            background_model=cfg.data.background_model,
            background_levels=cfg.data.background_levels,
        )
    if cfg.sampling.contraction == "on":
        raise ConfigError("sampling.contraction = 'on' is implemented for the hash-grid field only")
    coarse = make_field(cfg.field)
    fine = make_field(cfg.field) if cfg.sampling.hierarchical else None
    return NerfModel(coarse, fine, box, cfg.sampling, tuple(background))
