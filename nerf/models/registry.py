"""The model kinds: which model a run config describes, what it can do, and what a step costs.

The one place that tells the kinds apart (by ``cfg.field.kind``): the trainer builds with
:func:`make_model`, :func:`nerf.engine.rundir.load_run` rebuilds a trained run with it before
loading its weights, and the adaptive rules, the memory budget and the trainer ask
:func:`model_kind` what a kind supports instead of testing types.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import nn

from nerf import config as C
from nerf.fields.mlp import make_field
from nerf.models.fast import FastModel
from nerf.models.vanilla import NerfModel
from nerf.types import SceneBox
from pipeline.core.errors import ConfigError

# Bytes per sample of one training step (forward activations, their gradients, the packed-sample
# bookkeeping), rounded up from the peak memory of real steps
# (docs/decisions.md#nerf-step-memory-estimate).
HASHGRID_SAMPLE_BYTES = 320
MLP_SAMPLE_BYTES_PER_UNIT = 6  # per sample and hidden unit (trunk layers and colour head)


def _hashgrid_ray_bytes(cfg: C.RunConfig) -> int:
    s = cfg.sampling
    steps = s.march_steps
    if s.contraction == "on":  # the steps outside the box (nerf.components.contraction)
        steps += 2 * s.contraction_steps
    return steps * HASHGRID_SAMPLE_BYTES


def _mlp_ray_bytes(cfg: C.RunConfig) -> int:
    s, f = cfg.sampling, cfg.field
    samples = s.n_coarse + (s.n_fine + s.n_coarse if s.hierarchical else 0)
    return samples * (f.width * f.depth + f.color_width) * MLP_SAMPLE_BYTES_PER_UNIT


def _build_hashgrid(cfg: C.RunConfig, box: SceneBox, background) -> nn.Module:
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


def _build_mlp(cfg: C.RunConfig, box: SceneBox, background) -> nn.Module:
    if cfg.sampling.contraction == "on":
        raise ConfigError("sampling.contraction = 'on' is implemented for the hash-grid field only")
    coarse = make_field(cfg.field)
    fine = make_field(cfg.field) if cfg.sampling.hierarchical else None
    return NerfModel(coarse, fine, box, cfg.sampling, tuple(background))


@dataclass(frozen=True)
class ModelKind:
    """What a model kind supports (the adaptive rules only decide what the kind can use)."""

    name: str
    fused_kernels: bool  # uses the C++ kernels of nerf.kernels (built before the training clock)
    unbounded: bool  # contraction, a learned background and the distortion loss apply
    view_dependence_probe: bool  # the probe can measure whether the view direction pays
    # training-step memory per ray (nerf.engine.budget)
    step_bytes_per_ray: Callable[[C.RunConfig], int]
    build: Callable[[C.RunConfig, SceneBox, object], nn.Module]  # (cfg, box, background) -> model


MODELS: dict[str, ModelKind] = {
    "hashgrid": ModelKind("hashgrid", True, True, True, _hashgrid_ray_bytes, _build_hashgrid),
    "mlp": ModelKind("mlp", False, False, False, _mlp_ray_bytes, _build_mlp),
}


def model_kind(cfg: C.RunConfig) -> ModelKind:
    """The :class:`ModelKind` of ``cfg``'s field."""
    try:
        return MODELS[cfg.field.kind]
    except KeyError:
        raise ConfigError(
            f"field.kind {cfg.field.kind!r} is not a model kind; known: {sorted(MODELS)}"
        ) from None


def make_model(cfg: C.RunConfig, box: SceneBox, background) -> nn.Module:
    """The model of ``cfg``: the paper MLP with coarse (+ fine, when hierarchical) networks, or the
    fast hash grid.

    ``background``: the fixed RGB behind the volume (a sequence of 3 floats).
    ``sampling.contraction`` builds a contracted fast model only when it says ``"on"`` (the trainer
    resolves ``"auto"`` from the data first; an undecided ``"auto"`` builds the uncontracted model,
    docs/decisions.md#nerf-undecided-contraction).
    """
    return model_kind(cfg).build(cfg, box, background)
