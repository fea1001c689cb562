"""The view-dependence probe: two short fits of the run's field, with and without the view
direction, scored on held-out training views; view dependence is kept only when it pays on new
viewpoints (docs/decisions.md#nerf-view-dependence-probe).

Entry points: :func:`settle_view_dependence` (the decision) and :func:`probe_view_dependence` (the
two fits and their PSNR).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from nerf import config as C
from nerf.adaptive.rules import Decision
from nerf.components.rays import view_rays
from nerf.data.loader import SceneData
from nerf.data.sparse_depth import SparseDepth
from nerf.engine.optim import adam
from nerf.engine.raypool import build_depth_pool
from nerf.engine.step import small_factor, small_view, train_step
from nerf.models.base import run_callbacks
from nerf.models.registry import make_model, model_kind
from nerf.types import RayBatch
from pipeline.core.metrics import psnr_from_mse

PROBE_STEPS = 100  # steps of each probe fit
PROBE_BATCH = 1024  # rays per probe step (at most; the run's own batch when smaller)
# probe images are box-downscaled to at most this many pixels per side (halved while the training
# views' pixels exceed PROBE_MAX_RAYS): at 64 px a diffuse object gained more from the direction
# than a glossy one (docs/decisions.md#nerf-view-dependence-probe)
PROBE_SIDE = 256
PROBE_MAX_RAYS = 1 << 21  # the probe's rays in memory, at most (about 75 MB)
PROBE_MARCH_SIDE = 64  # the fits march as coarsely as pixels of this many per side allow
PROBE_SCORE_RAYS = 1 << 14  # held-out pixels scored (a seeded draw where there are more)
# every 4th training view (from the 3rd) is held out of the probe fits and scores them
PROBE_HOLDOUT = 4
# view dependence must beat its absence on the held-out views by this much (dB): more than a
# diffuse scene's own gain from the direction in the probe's short fits
# (docs/decisions.md#nerf-view-dependence-probe)
PROBE_MARGIN_DB = 0.5
# the pair of fits runs with each of these seeds, and view dependence is on only when every pair
# shows the margin: one pair's gain varies by +-2 dB with the seed on a scene textured everywhere
# (docs/decisions.md#nerf-view-dependence-probe); a pair that says off ends the probe
PROBE_SEEDS = (0, 1)
PROBE_MIN_MARCH = 64  # the probe's marching steps along the box diagonal, at least


def probe_march_steps(march_steps: int, factor: int) -> int:
    """Marching steps of the probe's fits: the run's, made coarser by the probe images' downscale
    ``factor`` (their pixels are that much wider, so one step per footprint needs that many fewer
    steps), at least :data:`PROBE_MIN_MARCH` and never more than the run's
    (docs/decisions.md#nerf-view-dependence-probe)."""
    return min(march_steps, max(PROBE_MIN_MARCH, math.ceil(march_steps / factor)))


def settle_view_dependence(
    cfg: C.RunConfig, data: SceneData, undecided: Decision, depth: SparseDepth | None = None
) -> Decision:
    """The view-dependence decision nothing in the data's metadata could make
    (:func:`nerf.adaptive.rules.view_dependence` left it ``None``); ``depth``: the run's sparse
    depth, which the probe's fits use as the run does."""
    if not model_kind(cfg).view_dependence_probe:
        return Decision(
            "view_dependence", True, f"{undecided.reason}; no probe for the paper model: kept on"
        )
    t0 = time.perf_counter()
    pairs, on = [], True
    for seed in PROBE_SEEDS:
        with_vd, without, what = probe_view_dependence(cfg, data, seed, depth)
        pairs.append(
            f"seed {seed}: {with_vd:.2f} dB with the view direction, {without:.2f} without"
        )
        if not with_vd > without + PROBE_MARGIN_DB:
            on = False
            break
    return Decision(
        "view_dependence",
        on,
        f"probe on {what} ({PROBE_STEPS} steps each, {time.perf_counter() - t0:.1f} s): "
        f"{'; '.join(pairs)} -> {'on' if on else 'off'} (on needs {PROBE_MARGIN_DB} dB more with "
        f"each of {len(PROBE_SEEDS)} seeds)",
    )


def probe_side(cams: list) -> int:
    """The probe images' largest side: :data:`PROBE_SIDE`, halved while the views downscaled to it
    hold more than :data:`PROBE_MAX_RAYS` pixels (never below :data:`PROBE_MARCH_SIDE`)."""
    side = PROBE_SIDE
    while (
        side > PROBE_MARCH_SIDE
        and sum((c.w // small_factor(c, side)) * (c.h // small_factor(c, side)) for c in cams)
        > PROBE_MAX_RAYS
    ):
        side //= 2
    return side


def probe_split(n_views: int) -> tuple[list[int], str]:
    """Which training views the probe holds out (every :data:`PROBE_HOLDOUT`-th), and how to say so.
    With fewer than 3 views none can be spared: ``[]`` (the probe then holds out pixels)."""
    held = (
        [i for i in range(n_views) if i % PROBE_HOLDOUT == PROBE_HOLDOUT // 2]
        if n_views >= 3
        else []
    )
    return held, (f"{len(held)} held-out training views" if held else "held-out training pixels")


def probe_view_dependence(
    cfg: C.RunConfig, data: SceneData, seed: int = 0, depth: SparseDepth | None = None
) -> tuple[float, float, str]:
    """PSNR (linear) on held-out training views of two short fits of ``cfg``'s field at
    :func:`probe_side`, with and without the view direction: ``(with, without, what was held
    out)``; at most :data:`PROBE_SCORE_RAYS` held-out pixels are scored.

    Whole views are held out (:func:`probe_split`), not pixels of the views the fits see
    (docs/decisions.md#nerf-view-dependence-probe). Both fits see the same batches from the same
    initial weights, except for the colour head's input; the fit with the direction gets all of it
    from the first step (no warm-up). With ``depth``, the fits train the sparse depth of the views
    they see as the run does (``train.sparse_depth_rays`` a step).
    """
    views = data.splits["train"]
    side = probe_side(views.cams)
    small = [small_view(views, i, side) for i in range(len(views))]
    rays = [view_rays(pose, cam) for _, cam, pose in small]
    o = torch.cat([r[0].reshape(-1, 3) for r in rays])
    d = torch.cat([r[1].reshape(-1, 3) for r in rays])
    rgb = torch.cat(
        [
            torch.from_numpy(np.ascontiguousarray(img.reshape(-1, 3), np.float32))
            for img, _, _ in small
        ]
    )
    held_views, what = probe_split(len(views))
    # the finest probe pixels set the march (views of different sizes are downscaled by different
    # factors)
    march = probe_march_steps(
        cfg.sampling.march_steps, min(small_factor(c, PROBE_MARCH_SIDE) for c in views.cams)
    )
    if held_views:
        view_of = torch.cat(
            [torch.full((r[0].shape[0] * r[0].shape[1],), i) for i, r in enumerate(rays)]
        )
        mask = ~torch.isin(view_of, torch.tensor(held_views))
    else:
        mask = torch.ones(len(o), dtype=torch.bool)
        mask[
            torch.randperm(len(o), generator=torch.Generator().manual_seed(seed))[: len(o) // 8]
        ] = False
    fit, held = torch.nonzero(mask)[:, 0], torch.nonzero(~mask)[:, 0]
    if len(held) > PROBE_SCORE_RAYS:
        draw = torch.randperm(len(held), generator=torch.Generator().manual_seed(seed))
        held = held[draw[:PROBE_SCORE_RAYS]]
    t = cfg.train
    known = (  # the sparse depth of the views the fits see
        None if depth is None else build_depth_pool(depth, keep=~np.isin(depth.view, held_views))
    )
    scores = []
    for vd in (True, False):
        probe_cfg = C.replace(
            cfg,
            field={"view_dependence": vd, "dir_warmup_steps": 0},  # the whole direction
            sampling={"march_steps": march},
        )
        torch.manual_seed(seed)
        model = make_model(probe_cfg, data.box, data.background)
        opt = adam(list(model.parameters()), t)
        gen = torch.Generator().manual_seed(seed)
        callbacks = model.training_callbacks(gen)
        model.train()
        for step in range(PROBE_STEPS):
            run_callbacks(callbacks, "before_step", step)
            idx = fit[torch.randint(0, len(fit), (min(t.batch_rays, PROBE_BATCH),), generator=gen)]
            train_step(
                model,
                opt,
                RayBatch(o[idx], d[idx]),
                rgb[idx],
                gen,
                t.lr,
                None,
                loss_space=t.loss_space,
                chroma_weight=t.chroma_weight,
                depth_rays=None if known is None else known.batch(t.sparse_depth_rays, gen),
                depth_weight=t.sparse_depth_weight,
            )
        model.eval()
        with torch.no_grad():
            pred = torch.cat(
                [
                    model(
                        RayBatch(o[held[i : i + t.chunk_rays]], d[held[i : i + t.chunk_rays]])
                    ).fine.rgb
                    for i in range(0, len(held), t.chunk_rays)
                ]
            )
        scores.append(psnr_from_mse(float(torch.mean((pred - rgb[held]) ** 2))))
    return scores[0], scores[1], f"{what} at {side} px, {march} marching steps"
