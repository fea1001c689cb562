"""What every radiance model offers the trainer, export and inference, and its training hooks.

A model maps a :class:`~nerf.types.RayBatch` to a :class:`~nerf.models.vanilla.RenderResult`; fields
and densities live in the normalised scene box (:class:`~nerf.types.SceneBox`). Work a model needs
between steps (an occupancy-grid update, a warm-up schedule) is a :class:`TrainingCallback` the
model hands the trainer, which never asks what kind of model it holds (nerfstudio's training
callbacks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch
from torch import Tensor, nn

from nerf.fields.mlp import FieldOutput

CallbackLocation = Literal["before_step", "after_step"]


@dataclass(frozen=True)
class TrainingCallback:
    """``fn(step)`` called at ``where`` of every training step (``step``: steps done before it)."""

    where: CallbackLocation
    fn: Callable[[int], None]


class RadianceModel(nn.Module):
    """The interface of the models in :mod:`nerf.models.registry` (subclasses implement
    ``forward``)."""

    def training_callbacks(self, generator: torch.Generator | None) -> list[TrainingCallback]:
        """The work this model needs between steps; ``generator`` draws any randomness it uses."""
        return []

    def occupancy_grid(self):
        """The occupancy grid the model skips empty space with, or None (the box refit reads it)."""
        return None

    def density_fn(self, occupancy: bool = True) -> Callable[[Tensor], Tensor]:
        """``[n, 3]`` normalised points -> ``[n]`` the density ``sigma_n`` the model renders with
        (times the occupancy grid when ``occupancy`` and the model has one)."""
        raise NotImplementedError

    def colour_field(self) -> Callable[[Tensor, Tensor], FieldOutput]:
        """``(x [n, 3] normalised, d [n, 3] unit) -> FieldOutput``: the field colours come from."""
        raise NotImplementedError


def run_callbacks(callbacks: list[TrainingCallback], where: CallbackLocation, step: int) -> None:
    """Call every callback registered at ``where``, in order."""
    for cb in callbacks:
        if cb.where == where:
            cb.fn(step)
