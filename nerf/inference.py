"""The one way to open a trained run for inference, and the depth it renders.

:func:`open_run` is what render, export, eval and the viewer call: it refuses a render chunk that
cannot fit in memory before reading any weights, rebuilds the model from the run's config
(:func:`nerf.engine.rundir.load_run`) and resolves the precision its evaluation uses.

Depth: a render gives ``ray_t`` along unit rays (world units); :func:`masked_z_depth` turns it into
``z_depth`` along the optical axis, 0 where the opacity is below :data:`OPACITY_FOR_DEPTH` (no
surface there).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from nerf import config as C
from nerf.engine import rundir
from nerf.engine.budget import chunk_memory_bytes
from nerf.engine.precision import autocast_factory, resolve_precision
from pipeline.core.conventions import Pinhole, z_from_ray_t
from pipeline.core.machine import check_memory

OPACITY_FOR_DEPTH = 0.5  # a pixel has a surface (a depth) where the rendered opacity reaches this


class OpenRun(NamedTuple):
    """A trained run ready to render."""

    cfg: C.RunConfig  # the run's resolved config (config.json)
    model: torch.nn.Module  # in eval mode, on its device
    checkpoint: dict  # the checkpoint the weights came from (step, scene, ...)
    meta: dict  # the run's meta.json
    autocast: Callable | None  # the autocast its evaluation uses (None: fp32)
    precision: str  # "fp32" or "bf16"
    run_dir: Path


def check_render_memory(run_dir: Path) -> None:
    """Refuse (:class:`~pipeline.core.machine.ResourceError`) render chunks that cannot fit, before
    any weights are read; a directory without a config is left to :func:`open_run` to name."""
    if rundir.has_config(run_dir):
        saved = rundir.read_config(run_dir)
        check_memory(
            chunk_memory_bytes(saved),
            f"rendering chunks of {saved.train.chunk_rays} rays",
            allow=saved.train.allow_large_memory,
        )


def open_run(
    run_dir: str | Path, checkpoint: Path | None = None, device: torch.device | None = None
) -> OpenRun:
    """Open ``run_dir`` (its latest valid checkpoint, or ``checkpoint``) for rendering.

    Without ``checkpoint`` the run must be complete, as eval requires
    (:func:`nerf.engine.rundir.require_complete`): a killed run, or an interrupted resume that left
    an older final.pt, is refused rather than rendered from weights it did not end with. A caller
    naming ``checkpoint`` (a study scoring its timed checkpoints) chose the weights itself.

    Raises :class:`~nerf.engine.rundir.RunDirError` for a directory that is not a complete trained
    run and :class:`~pipeline.core.machine.ResourceError` for render chunks that do not fit in
    memory.
    """
    run_dir = Path(run_dir)
    check_render_memory(run_dir)
    if checkpoint is None and rundir.has_config(run_dir):
        rundir.require_complete(run_dir)
    cfg, model, ckpt, meta = rundir.load_run(run_dir, checkpoint, device)
    dev = model.background.device
    precision, _ = resolve_precision(cfg.train.precision, dev)
    return OpenRun(cfg, model, ckpt, meta, autocast_factory(precision, dev), precision, run_dir)


def masked_z_depth(
    ray_t: np.ndarray, opacity: np.ndarray, cam: Pinhole, dtype: type | None = np.float32
) -> np.ndarray:
    """``[h, w]`` ``z_depth`` (world units) of a render's ``ray_t`` ``[h, w]``; 0 where ``opacity``
    ``[h, w]`` is below :data:`OPACITY_FOR_DEPTH`. ``dtype`` None keeps the precision of the
    conversion (scores); float32 is what images, videos and the viewer store."""
    z = np.where(opacity >= OPACITY_FOR_DEPTH, z_from_ray_t(ray_t, cam), 0.0)
    return z if dtype is None else z.astype(dtype)
