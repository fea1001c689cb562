"""The optimiser of a run (Adam over the model and the appearance transforms)."""

from __future__ import annotations

import torch

from nerf import config as C
from nerf.components.appearance import AppearanceTransforms
from nerf.data.loader import SceneData


def build_appearance(cfg: C.RunConfig, data: SceneData) -> AppearanceTransforms | None:
    """The per-image colour transforms of ``cfg`` (``data.appearance`` on), one per training
    image."""
    return AppearanceTransforms(len(data.splits["train"])) if cfg.data.appearance == "on" else None


def build_optimiser(
    cfg: C.RunConfig, model: torch.nn.Module, appearance: AppearanceTransforms | None
) -> torch.optim.Optimizer:
    """Adam over the model's parameters (and, as a second group, the appearance transforms').

    PyTorch's fused Adam (one kernel over every parameter instead of the default per-tensor loop;
    docs/decisions.md#nerf-fused-adam) where this torch has it for the parameters' device, else the
    multi-tensor ``foreach`` one; the same update up to float rounding."""
    t = cfg.train
    groups = [{"params": list(model.parameters())}]
    if appearance is not None:
        groups.append({"params": list(appearance.parameters())})
    return adam(groups, t)


def adam(params, t: C.TrainConfig) -> torch.optim.Adam:
    """``TrainConfig``'s Adam over ``params`` (tensors or groups): fused where it can be (see
    :func:`build_optimiser`)."""
    kwargs = dict(lr=t.lr, eps=t.adam_eps, betas=(0.9, t.adam_beta2))
    try:
        return torch.optim.Adam(params, fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for this torch or device
        return torch.optim.Adam(params, foreach=True, **kwargs)
