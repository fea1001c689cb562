"""Training: a short loop over ``train_step``, ``evaluate`` and ``save_checkpoint``.

:func:`train` is the whole loop; setting up (data, adaptive decisions, model, optimiser, resume) is
:func:`start_run`, the files it writes are :mod:`nerf.engine.rundir`'s, and the device and precision
decisions are :mod:`nerf.engine.precision`'s.

Resuming restores the weights, the Adam state, the step (hence the learning-rate schedule) and the
state of the random generator that draws ray batches and stratified jitter, so a run that is
killed and resumed ends bit for bit where an uninterrupted run ends (CPU, same thread count).

One writer per run directory: :func:`train` holds :func:`~pipeline.core.fsutil.directory_lock` on it
from before it reads anything until the final checkpoint and meta.json are written, so a second
``train`` of the same directory is refused at once, naming the holder.

What a run that cannot train leaves behind: a config whose settings make an empty run (``iters < 1``,
``minutes <= 0``, ``batch_rays < 1``) is refused before anything is written (:func:`check_train_config`),
and a run that ends after 0 steps (a time budget shorter than one step) is an :class:`EmptyRunError`,
never ``complete: true``. A new run that fails before its first checkpoint removes the run files it
created (:func:`nerf.engine.rundir.remove_unfinished`): without a checkpoint there is nothing to render,
evaluate or resume, so its config.json and meta.json must not make the directory look like a run. A
failed ``resume`` removes nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from nerf import config as C
from nerf.adaptive import refit as R
from nerf.adaptive.rules import Decision, decide, decide_capture, decisions_to_json
from nerf.components.appearance import AppearanceTransforms
from nerf.components.colour import opponent_from_rgb, srgb_from_linear
from nerf.components.rays import render_view, view_rays
from nerf.data.loader import SceneData, Views, downscale_image, load_dataset, ray_pool
from nerf.engine import rundir
from nerf.engine.precision import autocast_factory, pick_device, resolve_precision
from nerf.engine.rundir import RunDirError, RunExistsError
from nerf.kernels import extensions as kernels
from nerf.models.registry import make_model
from nerf.models.vanilla import NerfModel
from nerf.types import RayBatch, SceneBox
from pipeline.core.conventions import Pinhole
from pipeline.core.errors import ConfigError, NerflabError
from pipeline.core.fsutil import directory_lock, package_versions, refuse_non_directory
from pipeline.core.machine import check_memory, machine_info
from pipeline.core.metrics import psnr_from_mse

log = logging.getLogger(__name__)


class NonFiniteError(NerflabError, RuntimeError):
    """A loss or gradient became NaN/inf; the step was not applied."""


class EmptyRunError(NerflabError, RuntimeError):
    """A run ended without a single training step (it is not marked complete)."""


def check_train_config(t: C.TrainConfig) -> None:
    """Refuse settings that make a run of no steps or of empty batches (:class:`ConfigError`)."""
    if t.iters < 1:
        raise ConfigError(
            f"train.iters must be 1 or more (a run of {t.iters} steps trains nothing), got {t.iters}"
        )
    if t.minutes is not None and not t.minutes > 0:
        raise ConfigError(
            f"train.minutes must be more than 0 (None: no time limit), got {t.minutes}"
        )
    if t.batch_rays < 1:
        raise ConfigError(
            f"train.batch_rays must be 1 or more: the batch size is {t.batch_rays} rays per step, "
            "and the loss of an empty batch is not a number"
        )


# Bytes per sample of one training step (forward activations, their gradients, the packed-sample
# bookkeeping), from the peak memory of real steps (the README gives the figures), rounded up: the
# check refuses only what cannot fit.
HASHGRID_SAMPLE_BYTES = 320
MLP_SAMPLE_BYTES_PER_UNIT = 6  # per sample and hidden unit (trunk layers and colour head)
STEP_BASE_BYTES = 256 << 20  # the process, the model and the ray pool's share


def step_memory_bytes(cfg: C.RunConfig) -> int:
    """Estimated peak memory of one training step of ``cfg`` (before the adaptive rules, which only
    lower the marching steps): rays x samples per ray x bytes per sample, plus a base."""
    t, s, f = cfg.train, cfg.sampling, cfg.field
    if isinstance(f, C.HashGridFieldConfig):
        steps = s.march_steps
        if s.contraction == "on":  # the steps outside the box (nerf.components.contraction)
            steps += 2 * s.contraction_steps
        per_ray = steps * HASHGRID_SAMPLE_BYTES
    else:
        samples = s.n_coarse + (s.n_fine + s.n_coarse if s.hierarchical else 0)
        per_ray = samples * (f.width * f.depth + f.color_width) * MLP_SAMPLE_BYTES_PER_UNIT
    return STEP_BASE_BYTES + t.batch_rays * per_ray


def chunk_memory_bytes(cfg: C.RunConfig) -> int:
    """Estimated peak memory of rendering one chunk of ``cfg.train.chunk_rays`` rays (no gradients:
    half a training sample's bytes)."""
    per_ray = (step_memory_bytes(C.replace(cfg, train={"batch_rays": 1})) - STEP_BASE_BYTES) // 2
    return STEP_BASE_BYTES + cfg.train.chunk_rays * per_ray


def check_step_memory(cfg: C.RunConfig) -> None:
    """Refuse (:class:`~pipeline.core.machine.ResourceError`) a step that cannot fit in the available memory."""
    check_memory(
        step_memory_bytes(cfg),
        f"a training step of {cfg.train.batch_rays} rays ({cfg.preset} preset)",
        allow=cfg.train.allow_large_memory,
    )


# --------------------------------------------------------------------------------------------
# Steps


@dataclass
class StepResult:
    loss: float  # coarse + fine MSE of the step
    psnr: float  # of the final (fine) estimate, linear RGB
    lr: float  # learning rate the step used
    samples_per_ray: float = float(
        "nan"
    )  # field evaluations per ray, all networks (what a step's cost follows)


def lr_at(step: int, t: C.TrainConfig, seconds: float | None = None) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` at ``lr_decay_steps`` (the paper's schedule), or at the
    end of the ``minutes`` budget with ``lr_schedule = "time"`` (``seconds``: training time so far)."""
    if t.lr_schedule == "time" and t.minutes and seconds is not None:
        frac = min(seconds / (t.minutes * 60.0), 1.0)
    else:
        frac = step / t.lr_decay_steps
    return t.lr * (t.lr_final / t.lr) ** frac


def train_step(
    model: NerfModel,
    opt: torch.optim.Optimizer,
    rays: RayBatch,
    target: torch.Tensor,
    generator: torch.Generator,
    lr: float,
    autocast: Callable | None,
    appearance: AppearanceTransforms | None = None,
    image_ids: torch.Tensor | None = None,
    appearance_reg: float = 0.0,
    loss_space: str = "linear",
    chroma_weight: float = 1.0,
) -> StepResult:
    """One optimisation step; raises :class:`NonFiniteError` (weights untouched) on NaN/inf.

    ``target``: ``[n, 3]`` linear RGB of the ``n`` rays. ``appearance``: per-image colour transforms
    applied to the rendered colour of rays from training images ``image_ids`` ``[n]``, their distance
    from identity weighted by ``appearance_reg`` in the loss (:mod:`nerf.components.appearance`). ``loss_space``: the
    squared error is taken in ``"linear"`` RGB or in ``"srgb"`` (:mod:`nerf.components.colour`), its chroma weighted by
    ``chroma_weight`` (:func:`colour_loss`); the PSNR returned is linear either way.
    """
    if target.shape[0] == 0:
        raise ConfigError(
            "the batch holds 0 rays (batch size 0): the loss of an empty batch is not a number; "
            "use 1 or more rays per step"
        )
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    ctx = autocast() if autocast is not None else contextlib.nullcontext()
    with ctx:
        r = model(rays, generator=generator, train=True)

    def seen(rgb: torch.Tensor) -> torch.Tensor:  # the colour the training image's camera recorded
        return rgb.float() if appearance is None else appearance(rgb.float(), image_ids)

    pred_f = seen(r.fine.rgb)
    mse_f = torch.mean((pred_f - target) ** 2)  # linear: what the step reports as its PSNR
    plain = loss_space == "linear" and chroma_weight == 1.0
    loss = mse_f if plain else colour_loss(pred_f, target, loss_space, chroma_weight)
    if r.coarse is not None:
        loss = loss + colour_loss(seen(r.coarse.rgb), target, loss_space, chroma_weight)
    if r.regulariser is not None:
        loss = loss + r.regulariser.float()
    if appearance is not None:
        loss = loss + appearance_reg * appearance.regulariser()
    if not torch.isfinite(loss):
        raise NonFiniteError(
            f"loss is {loss.item()} (non-finite); the step was not applied. Check the data for "
            "NaN pixels or poses, or lower the learning rate"
        )
    loss.backward()
    params = list(model.named_parameters()) + (
        []
        if appearance is None
        else [(f"appearance.{n}", p) for n, p in appearance.named_parameters()]
    )
    bad = non_finite_gradients(params)
    if bad:
        opt.zero_grad(set_to_none=True)
        raise NonFiniteError(f"non-finite gradients in {bad[:3]}; the step was not applied")
    opt.step()
    return StepResult(loss.item(), psnr_from_mse(mse_f.item()), lr, float(r.n_samples))


def colour_loss(
    pred: torch.Tensor, target: torch.Tensor, loss_space: str, chroma_weight: float = 1.0
) -> torch.Tensor:
    """Mean squared error of ``[n, 3]`` linear colours, taken in ``"linear"`` RGB or in ``"srgb"`` (:mod:`nerf.components.colour`).

    ``chroma_weight`` != 1 weights the two chroma components of the residual (in the orthonormal opponent
    basis, :func:`nerf.components.colour.opponent_from_rgb`) against its luminance; 1 is the plain RGB error."""
    if loss_space == "srgb":
        pred, target = srgb_from_linear(pred), srgb_from_linear(target)
    if chroma_weight == 1.0:
        return torch.mean((pred - target) ** 2)
    r2 = opponent_from_rgb(pred - target) ** 2  # [n, 3] (Y, C1, C2)
    return torch.mean(r2[:, 0] + chroma_weight * (r2[:, 1] + r2[:, 2])) / 3.0


def non_finite_gradients(params: list[tuple[str, torch.nn.Parameter]]) -> list[str]:
    """Names of the parameters whose gradient holds a NaN or inf. One sum per gradient first (a NaN or
    inf anywhere makes its sum non-finite; one read, no mask): only when a sum is not finite are the
    elements inspected (a sum can overflow where every element is finite, which is then no error)."""
    with_grad = [(n, p.grad) for n, p in params if p.grad is not None]
    if not with_grad or bool(
        torch.isfinite(torch.stack([g.sum() for _, g in with_grad]).float()).all()
    ):
        return []
    return [n for n, g in with_grad if not torch.isfinite(g).all()]


def _small_factor(cam: Pinhole, max_side: int) -> int:
    """The box-downscale factor that brings ``cam`` to at most ``max_side`` pixels per side."""
    return max(1, math.ceil(max(cam.w, cam.h) / max_side))


def _small_view(views: Views, i: int, max_side: int) -> tuple[np.ndarray, Pinhole, np.ndarray]:
    """View ``i`` box-downscaled to at most ``max_side`` pixels per side: (image, camera, pose)."""
    k = _small_factor(views.cams[i], max_side)
    return downscale_image(views.images[i], k), views.cams[i].downscaled(k), views.poses[i]


def evaluate(
    model: NerfModel, views: Views, index: int, max_side: int, chunk: int, autocast=None
) -> float:
    """PSNR (linear RGB) of one held-out view rendered at most ``max_side`` pixels per side."""
    img, cam, pose = _small_view(views, index, max_side)
    out = render_view(model, pose, cam, chunk, autocast)
    mse = float(torch.mean((out["rgb"] - torch.from_numpy(img)) ** 2))
    return psnr_from_mse(mse)


# --------------------------------------------------------------------------------------------
# Setting up


class TrainClock:
    """Training seconds so far (this and earlier sessions), validation and checkpoint I/O excluded."""

    def __init__(self, before: float = 0.0):
        self.before = before  # seconds trained by earlier sessions of this run
        self._t0 = time.perf_counter()
        self._paused = 0.0  # seconds of this session spent validating and checkpointing

    def __call__(self) -> float:
        return self.before + time.perf_counter() - self._t0 - self._paused

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """Time spent inside does not count as training."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._paused += time.perf_counter() - t0


class RayRate:
    """Rays per second over the steps since the last :meth:`take`."""

    def __init__(self):
        self._t0, self._rays = time.perf_counter(), 0

    def add(self, n_rays: int) -> None:
        self._rays += n_rays

    def take(self) -> float:
        now = time.perf_counter()
        rate = self._rays / max(now - self._t0, 1e-9)
        self._t0, self._rays = now, 0
        return rate


@dataclass
class Run:
    """Everything a training session holds (mutable: ``step`` advances)."""

    cfg: C.RunConfig  # resolved (adaptive decisions applied)
    run_dir: Path
    data: SceneData
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    gen: torch.Generator  # draws ray batches and jitter; saved with every checkpoint
    device: torch.device
    autocast: Callable | None
    step: int  # steps done
    clock: TrainClock
    rays: tuple[
        torch.Tensor, torch.Tensor, torch.Tensor
    ]  # training pool: origins, dirs, rgb [n_pool, 3] each
    val_views: Views  # the validation split (the training split when there is none)
    meta: dict  # meta.json as written
    pending_times: list[float] = field(
        default_factory=list
    )  # training times still to checkpoint at
    base_cfg: C.RunConfig | None = (
        None  # the config before the adaptive rules (re-decided after a box refit)
    )
    refit: R.RefitState = R.RefitState()  # the occupancy history that decides the one box refit
    appearance: AppearanceTransforms | None = (
        None  # per-training-image colour transforms (data.appearance on)
    )
    pixels_per_image: int = (
        1  # training images all have this many pixels: a pool index // it is the image
    )


def build_appearance(cfg: C.RunConfig, data: SceneData) -> AppearanceTransforms | None:
    """The per-image colour transforms of ``cfg`` (``data.appearance`` on), one per training image."""
    return AppearanceTransforms(len(data.splits["train"])) if cfg.data.appearance == "on" else None


def build_optimiser(
    cfg: C.RunConfig, model: torch.nn.Module, appearance: AppearanceTransforms | None
) -> torch.optim.Optimizer:
    """Adam over the model's parameters (and, as a second group, the appearance transforms').

    PyTorch's fused Adam (one kernel over every parameter, much cheaper than the default per-tensor loop
    over a hash table's millions of entries; README, "Presets") where this torch has it for the
    parameters' device, else the multi-tensor ``foreach`` one; the same update up to float rounding."""
    t = cfg.train
    groups = [{"params": list(model.parameters())}]
    if appearance is not None:
        groups.append({"params": list(appearance.parameters())})
    return adam(groups, t)


def adam(params, t: C.TrainConfig) -> torch.optim.Adam:
    """``TrainConfig``'s Adam over ``params`` (tensors or groups): fused where it can be (see :func:`build_optimiser`)."""
    kwargs = dict(lr=t.lr, eps=t.adam_eps, betas=(0.9, t.adam_beta2))
    try:
        return torch.optim.Adam(params, fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for this torch or device
        return torch.optim.Adam(params, foreach=True, **kwargs)


def build_model(cfg: C.RunConfig, data: SceneData) -> torch.nn.Module:
    return make_model(cfg, data.box, data.background)


def _adapt(
    cfg: C.RunConfig, data: SceneData, earlier: list[dict] = ()
) -> tuple[C.RunConfig, list[dict]]:
    """The adaptive rules applied to ``cfg`` (when it asks for them) and the decisions as JSON.

    ``earlier``: the decisions this run took before (meta.json of a resumed run, the decisions before
    a box refit); a view dependence the probe measured then is kept, not measured again.
    """
    if not cfg.adaptive:
        cfg, dec = decide_capture(cfg, data)
        for d in dec:
            log.info("decision: %s = %s (%s)", d.name, d.value, d.reason)
        return cfg, decisions_to_json(dec)
    cfg, dec = decide(cfg, data)
    measured = next(
        (
            d
            for d in earlier
            if d.get("name") == "view_dependence" and isinstance(d.get("value"), bool)
        ),
        None,
    )
    dec = [
        _undecided_view_dependence(cfg, data, d, measured)
        if d.name == "view_dependence" and d.value is None
        else d
        for d in dec
    ]
    vd = next(d.value for d in dec if d.name == "view_dependence")
    cfg = C.replace(cfg, field={"view_dependence": bool(vd)})
    for d in dec:
        log.info("decision: %s = %s (%s)", d.name, d.value, d.reason)
    return cfg, decisions_to_json(dec)


def _undecided_view_dependence(
    cfg: C.RunConfig, data: SceneData, undecided: Decision, measured: dict | None
) -> Decision:
    if measured is not None:
        reason = measured["reason"]
        return Decision(
            "view_dependence",
            measured["value"],
            reason
            if reason.startswith("measured earlier")
            else f"measured earlier in this run: {reason}",
        )
    return _settle_view_dependence(cfg, data, undecided)


PROBE_STEPS = 100  # steps of each probe fit
PROBE_BATCH = 1024  # rays per probe step (at most; the run's own batch when smaller)
PROBE_SIDE = 64  # probe images are box-downscaled to at most this many pixels per side
PROBE_HOLDOUT = (
    4  # every 4th training view (from the 3rd) is held out of the probe fits and scores them
)
PROBE_MARGIN_DB = (
    0.5  # view dependence must beat its absence on the held-out views by this much: more than
)
# a diffuse scene's own gain from the direction in the probe's short fits (README, view dependence)
PROBE_MIN_MARCH = 64  # the probe's marching steps along the box diagonal, at least


def probe_march_steps(march_steps: int, factor: int) -> int:
    """Marching steps of the probe's fits: the run's, made coarser by the probe images' downscale ``factor``
    (their pixels are that much wider, so one step per footprint needs that many fewer steps), at least
    :data:`PROBE_MIN_MARCH` and never more than the run's. Samples dominate a probe step's cost, and the
    probe runs before the training budget starts (README, view dependence)."""
    return min(march_steps, max(PROBE_MIN_MARCH, math.ceil(march_steps / factor)))


def _settle_view_dependence(cfg: C.RunConfig, data: SceneData, undecided: Decision) -> Decision:
    """The view-dependence decision nothing in the data's metadata could make (see nerf.adaptive.rules)."""
    if not isinstance(cfg.field, C.HashGridFieldConfig):
        return Decision(
            "view_dependence", True, f"{undecided.reason}; no probe for the paper model: kept on"
        )
    t0 = time.perf_counter()
    with_vd, without, what = probe_view_dependence(cfg, data)
    on = with_vd > without + PROBE_MARGIN_DB
    return Decision(
        "view_dependence",
        on,
        f"probe on {what} ({PROBE_STEPS} steps each, {time.perf_counter() - t0:.1f} s): "
        f"{with_vd:.2f} dB with the view direction, {without:.2f} dB without -> "
        f"{'on' if on else 'off'} (on needs {PROBE_MARGIN_DB} dB more)",
    )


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
    cfg: C.RunConfig, data: SceneData, seed: int = 0
) -> tuple[float, float, str]:
    """PSNR (linear) on held-out training views of two short fits of ``cfg``'s field at
    :data:`PROBE_SIDE`, with and without the view direction: ``(with, without, what was held out)``.

    Whole views are held out (:func:`probe_split`), not pixels of the views the fits see: a colour
    head given the direction fits the views it sees faster even on a Lambertian object (the direction
    is one more input that varies across each image), which held-out pixels of the same views reward
    and a new viewpoint does not (the README gives the figures). Both fits see the same batches from the same
    initial weights but the colour head's input, with the whole direction (no warm-up).
    """
    views = data.splits["train"]
    small = [_small_view(views, i, PROBE_SIDE) for i in range(len(views))]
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
    # the finest probe pixels set the march (views of different sizes are downscaled by different factors)
    march = probe_march_steps(
        cfg.sampling.march_steps, min(_small_factor(c, PROBE_SIDE) for c in views.cams)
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
    t = cfg.train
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
        model.train()
        for step in range(PROBE_STEPS):
            if hasattr(model, "before_step"):
                model.before_step(step, gen)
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
    return scores[0], scores[1], f"{what}, {march} marching steps"


def _prepare_new_run_dir(run_dir: Path) -> None:
    if rundir.has_config(run_dir) and rundir.latest_checkpoint(run_dir) is not None:
        raise RunExistsError(
            f"{run_dir}: already holds a trained run; resume it or choose another run directory"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    rundir.clear_metrics(run_dir)


def _resume(
    run_dir: Path,
    found: tuple[Path, dict] | None,
    cfg: C.RunConfig,
    data: SceneData,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    device: torch.device,
    appearance: AppearanceTransforms | None = None,
) -> tuple[int, float]:
    """Restore the latest valid checkpoint (``found``: :func:`nerf.engine.rundir.load_latest_checkpoint`'s
    answer) into ``model``, ``opt``, ``gen`` and torch's RNG; returns ``(step, training seconds before)``."""
    if found is None:
        raise RunDirError(f"{run_dir}: cannot resume: no checkpoint to resume from")
    ck, state = found
    if state["data_fingerprint"] != data.fingerprint:
        raise RunDirError(
            f"{run_dir}: checkpoint was trained on different data "
            f"({state['data_fingerprint']} != {data.fingerprint})"
        )
    saved = rundir.read_config(run_dir)
    if (saved.field, saved.sampling, saved.data) != (cfg.field, cfg.sampling, cfg.data):
        raise RunDirError(
            f"{run_dir}: cannot resume with a different model/sampling/data config than the run's "
            "config.json"
        )
    model.load_state_dict(state["model"])
    if appearance is not None:
        if "appearance" not in state:
            raise RunDirError(
                f"{ck}: the run learns per-image appearance but the checkpoint holds none"
            )
        appearance.load_state_dict(state["appearance"])
    opt.load_state_dict(state["optimizer"])
    gen.set_state(state["generator"].cpu() if device.type == "cpu" else state["generator"])
    torch.set_rng_state(state["torch_rng"])
    rundir.truncate_metrics(run_dir, state["step"])
    log.info("resumed %s at step %d", ck, state["step"])
    return state["step"], state.get("elapsed_s", 0.0)


def with_checkpoint_box(data: SceneData, scene: dict) -> SceneData:
    """``data`` with the box the run was trained in (a checkpoint's ``scene``): the loader's choice may
    have changed since (a newer rule, a dataset from elsewhere), the weights' frame has not."""
    box = SceneBox(tuple(scene["box_lo"]), tuple(scene["box_hi"]))
    if box == data.box:
        return data
    return dataclasses.replace(
        data,
        box=box,
        box_source="checkpoint",
        box_reason=f"the box the run was trained in (the data now gives {data.box_source})",
    )


def _run_meta(
    cfg: C.RunConfig,
    data_dir: str | Path,
    data: SceneData,
    device: torch.device,
    precision: str,
    why: str,
    model: torch.nn.Module,
    decisions: list[dict],
) -> dict:
    """meta.json of a run that has not finished yet (``complete: False``)."""
    train = data.splits["train"]
    return {
        "stage": "train",
        "run_format": rundir.RUN_FORMAT,
        "complete": False,
        "data_dir": str(Path(data_dir).resolve()),
        "data_fingerprint": data.fingerprint,
        "layout": data.layout,
        "image_size": [train.cams[0].w, train.cams[0].h],
        "n_train_images": len(train),
        "downscale": cfg.data.downscale,
        "device": str(device),
        "precision": precision,
        "precision_reason": why,
        "torch_threads": torch.get_num_threads(),
        "background": data.background,
        "box": {"lo": data.box.lo, "hi": data.box.hi},
        "n_params": sum(p.numel() for p in model.parameters()),
        "preset": cfg.preset,
        "decisions": decisions,
        "versions": package_versions(),
        "machine": machine_info(),
    }


def start_run(
    cfg: C.RunConfig,
    data_dir: str | Path,
    run_dir: Path,
    resume: bool,
    device: torch.device | None = None,
) -> Run:
    """Load the data, decide, build (or restore) the model and optimiser; write config.json and meta.json."""
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    device = device or pick_device()
    data = load_dataset(data_dir, cfg.data, splits=("train", "val"))
    if len(data.splits["train"]) == 1:
        log.warning(
            "%s: a single training view (%s): one view cannot constrain the geometry (any depth explains "
            "it); novel views will be wrong. Train on many views around the object",
            data.root,
            data.splits["train"].names[0],
        )
    base_cfg, refit, earlier = cfg, R.RefitState(), []
    found = (
        rundir.load_latest_checkpoint(run_dir, device) if resume else None
    )  # read once, used twice
    if found is not None:
        state = found[1]
        data = with_checkpoint_box(data, state["scene"])
        refit = R.RefitState.from_json(state.get("refit"))
        with contextlib.suppress(RunDirError):
            earlier = rundir.read_meta(run_dir).get("decisions", [])
    cfg, decisions = _adapt(cfg, data, earlier)
    decisions += [d for d in earlier if d.get("name") == "box_refit"]
    t = cfg.train
    precision, why = resolve_precision(t.precision, device)
    torch.manual_seed(t.seed)
    model = build_model(cfg, data).to(device)
    appearance = build_appearance(cfg, data)
    if appearance is not None:
        appearance.to(device)
    opt = build_optimiser(cfg, model, appearance)
    gen = torch.Generator(device=device)
    gen.manual_seed(t.seed)
    if resume:
        step, before = _resume(run_dir, found, cfg, data, model, opt, gen, device, appearance)
    else:
        _prepare_new_run_dir(run_dir)
        step, before = 0, 0.0
    rundir.write_config(run_dir, cfg)
    meta = _run_meta(cfg, data_dir, data, device, precision, why, model, decisions)
    rundir.write_meta(run_dir, meta)
    log.info(
        "precision: %s (%s); device %s, %d threads", precision, why, device, torch.get_num_threads()
    )
    rays = tuple(x.to(device) for x in ray_pool(data.splits["train"]))
    val = data.splits.get("val")
    if isinstance(cfg.field, C.HashGridFieldConfig):
        kernels.prepare(device)  # a first build on this CPU takes tens of seconds: not the budget's
    return Run(
        cfg=cfg,
        run_dir=run_dir,
        data=data,
        model=model,
        opt=opt,
        gen=gen,
        device=device,
        autocast=autocast_factory(precision, device),
        step=step,
        rays=rays,
        val_views=val if val is not None and len(val) else data.splits["train"],
        meta=meta,
        pending_times=sorted(x for x in t.ckpt_at_seconds if x > before),
        base_cfg=base_cfg,
        refit=refit,
        appearance=appearance,
        pixels_per_image=_pixels_per_image(data.splits["train"]),
        clock=TrainClock(before),
    )  # last: setting up is not training time


def _pixels_per_image(views: Views) -> int:
    """Pixels of each training image (the loader refuses a split of mixed sizes)."""
    return int(views.images.shape[1] * views.images.shape[2]) if len(views) else 1


# --------------------------------------------------------------------------------------------
# What the loop calls


def advance(run: Run) -> StepResult:
    """One step on a random batch of the training pool (after the model's per-step maintenance)."""
    t = run.cfg.train
    if hasattr(run.model, "before_step"):
        run.model.before_step(run.step, run.gen)
    origins, dirs, rgb = run.rays
    idx = torch.randint(0, origins.shape[0], (t.batch_rays,), generator=run.gen, device=run.device)
    ids = (
        idx // run.pixels_per_image if run.appearance is not None else None
    )  # the pool is image-major
    res = train_step(
        run.model,
        run.opt,
        RayBatch(origins[idx], dirs[idx]),
        rgb[idx],
        run.gen,
        lr_at(run.step, t, run.clock()),
        run.autocast,
        run.appearance,
        ids,
        run.cfg.data.appearance_reg,
        t.loss_space,
        t.chroma_weight,
    )
    run.step += 1
    return res


REFIT_VIEW_SIDE = (
    48  # training views are rendered at most this many pixels per side to find the surfaces
)
NO_REFIT = {
    "aabb": "the dataset's aabb is trusted",
    "checkpoint": "the run keeps the box it was trained in",
    "refit": "the box was refitted already",
}


def maybe_refit(run: Run) -> None:
    """After an occupancy update: once the occupied fraction settles, shrink the box to the object and
    restart the model there with capacity re-decided for the new box -- once per run (nerf.adaptive.refit)."""
    grid = getattr(run.model, "grid", None)
    if (
        run.refit.done
        or not run.cfg.sampling.box_refit
        or grid is None
        or int(grid.updates) <= len(run.refit.history)
    ):
        return
    history = run.refit.history + (grid.occupied_fraction(),)
    why_not = NO_REFIT.get(run.data.box_source)
    if run.cfg.data.background == "learned":
        why_not = "the environment is visible (learned background): the box also holds what the field paints of it"
    if run.cfg.sampling.contraction == "on":
        why_not = (
            "the space outside the box is contracted: the grid holds the scene out to infinity, and the box "
            "only says where space stops being linear"
        )
    if why_not:
        run.refit = R.RefitState(history, True)
        _record_refit(run, None, f"no refit: {why_not}", 0.0)
        return
    if not R.settled(history):
        run.refit = R.RefitState(history, False)
        return
    t0 = time.perf_counter()
    new, why = refit_box(run)
    run.refit = R.RefitState(history, True)
    seconds = time.perf_counter() - t0
    old = run.data.box
    reason = (
        f"at step {run.step} (occupied fraction {history[-1]:.1%} after {len(history)} updates): {why}; "
        f"box side {R.side(old.lo, old.hi):.3g}"
        + (f" -> {R.side(new.lo, new.hi):.3g}" if new else " kept")
        + f" ({seconds:.1f} s)"
    )
    if new is None:
        _record_refit(run, None, reason, seconds)
        return
    run.data = dataclasses.replace(run.data, box=new, box_source="refit", box_reason=reason)
    run.cfg, decisions = _adapt(run.base_cfg, run.data, run.meta.get("decisions", []))
    torch.manual_seed(run.cfg.train.seed + 1)
    run.model = build_model(run.cfg, run.data).to(run.device)
    run.model.train()
    run.opt = build_optimiser(
        run.cfg, run.model, run.appearance
    )  # the images' transforms carry over
    rundir.write_config(run.run_dir, run.cfg)
    earlier_refits = [d for d in run.meta.get("decisions", []) if d.get("name") == "box_refit"]
    run.meta = {
        **run.meta,
        "decisions": decisions + earlier_refits,
        "box": {"lo": new.lo, "hi": new.hi},
        "n_params": sum(p.numel() for p in run.model.parameters()),
    }
    _record_refit(run, new, reason, seconds, before=old)


def refit_box(run: Run) -> tuple[SceneBox | None, str]:
    """The refitted box of ``run`` (or ``None``) and what was measured (see :mod:`nerf.adaptive.refit`)."""
    grid, box, padding = run.model.grid, run.data.box, run.cfg.data.box_padding
    centres, rho = R.grid_cell_centres(grid.res, box.centre.numpy(), box.scale)
    half = box.scale / grid.res
    in_box = R.cells_in_box(centres, half, box.lo, box.hi)
    occupied = grid.occupied.cpu().numpy()
    views = training_surfaces(run)
    kept = R.kept_cells(occupied, centres, rho, in_box, views)
    found = R.refitted_box(kept, centres, half, box.lo, box.hi, padding)
    what = (
        f"{int(kept.sum())} of {int((occupied & in_box).sum())} occupied cells are not seen empty by "
        f"{len(views)} training views"
    )
    return (None if found is None else SceneBox(*found)), what


def training_surfaces(
    run: Run, max_side: int = REFIT_VIEW_SIDE
) -> list[tuple[np.ndarray, Pinhole, np.ndarray]]:
    """Per training view ``(pose, small camera, [h, w] surface depth)`` rendered at most ``max_side`` px."""
    views, t = run.data.splits["train"], run.cfg.train
    out = []
    run.model.eval()
    with torch.no_grad():
        for cam, pose in zip(views.cams, views.poses):  # cameras only: the images are not needed
            small = cam.downscaled(_small_factor(cam, max_side))
            r = render_view(run.model, pose, small, t.chunk_rays, run.autocast)
            out.append((pose, small, R.surface_depth(r["depth"].numpy(), r["opacity"].numpy())))
    run.model.train()
    return out


def _record_refit(
    run: Run, new: SceneBox | None, reason: str, seconds: float, before: SceneBox | None = None
) -> None:
    """The refit (or why there was none) as a decision in meta.json and the log."""
    old = before or run.data.box
    entry = {
        "name": "box_refit",
        "value": new is not None,
        "reason": reason,
        "step": run.step,
        "seconds": round(seconds, 3),
        "before": {"lo": list(old.lo), "hi": list(old.hi)},
    }
    if new is not None:
        entry["after"] = {"lo": list(new.lo), "hi": list(new.hi)}
    run.meta = {**run.meta, "decisions": [*run.meta.get("decisions", []), entry]}
    rundir.write_meta(run.run_dir, run.meta)
    log.info("decision: box_refit = %s (%s)", new is not None, reason)


def validate(run: Run) -> float:
    """PSNR of the first validation view (not training time); logged to metrics.jsonl."""
    t = run.cfg.train
    with run.clock.paused():
        run.model.eval()
        psnr = evaluate(run.model, run.val_views, 0, t.val_max_side, t.chunk_rays, run.autocast)
        run.model.train()
    rundir.append_metrics(
        run.run_dir, {"step": run.step, "val_psnr": psnr, "elapsed_s": run.clock()}
    )
    return psnr


def save_checkpoint(run: Run, name: str) -> None:
    """Everything a resume needs, as ``checkpoints/NAME`` (see :mod:`nerf.engine.rundir`)."""
    box = run.data.box
    state = {
        "step": run.step,
        "model": run.model.state_dict(),
        "optimizer": run.opt.state_dict(),
        "generator": run.gen.get_state(),
        "torch_rng": torch.get_rng_state(),
        "data_fingerprint": run.data.fingerprint,
        "config": C.to_dict(run.cfg),
        "scene": {
            "box_lo": list(box.lo),
            "box_hi": list(box.hi),
            "background": list(run.data.background),
        },
        "refit": run.refit.to_json(),
        "elapsed_s": run.clock(),
    }
    if run.appearance is not None:
        state["appearance"] = run.appearance.state_dict()
    rundir.write_checkpoint(rundir.checkpoint_dir(run.run_dir) / name, state)


def save_due_checkpoints(run: Run) -> None:
    """The periodic checkpoint (older ones pruned) and those at training times passed (not training time)."""
    t = run.cfg.train
    with run.clock.paused():
        if t.ckpt_every and run.step % t.ckpt_every == 0:
            save_checkpoint(run, rundir.periodic_checkpoint_name(run.step))
            rundir.prune_checkpoints(run.run_dir, t.keep_checkpoints)
        while run.pending_times and run.clock() >= run.pending_times[0]:
            save_checkpoint(run, rundir.timed_checkpoint_name(run.pending_times.pop(0)))


# --------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainResult:
    run_dir: Path
    steps: int  # steps done (this and earlier sessions)
    seconds: float  # training seconds (validation and checkpoints excluded)
    final_loss: float
    final_psnr: float  # of the last step's batch, linear RGB
    val_psnr: float | None  # of the first validation view at the end (None without validation)


def train(
    cfg: C.RunConfig,
    data_dir: str | Path,
    run_dir: str | Path,
    resume: bool = False,
    progress: Callable[[int, int, StepResult, float], None] | None = None,
    device: torch.device | None = None,
    on_step: Callable[[int, torch.nn.Module], None] | None = None,
) -> TrainResult:
    """Train ``cfg`` on ``data_dir`` into ``run_dir`` (see :mod:`nerf.engine.rundir` for what it writes);
    ``progress(step, iters, last step, seconds this session)`` is called after every step, and so is
    ``on_step(step, model)`` (the live model: copy it to keep it; its time is not training time).

    Holds the run directory's lock throughout (a second writer gets a
    :class:`~pipeline.core.fsutil.LockedError` at once); refuses a config of no steps
    (:func:`check_train_config`) and a ``run_dir`` that is a file before writing anything; a new run
    that fails before its first checkpoint removes the files it created (see the module docstring).
    """
    check_train_config(cfg.train)
    check_step_memory(cfg)
    run_dir = refuse_non_directory(run_dir)
    with directory_lock(run_dir, "training run"):
        made_dir = not run_dir.exists()
        created = {
            n
            for n in (rundir.CONFIG, rundir.META, rundir.METRICS, rundir.CHECKPOINTS)
            if not (run_dir / n).exists()
        }
        try:
            return _train_locked(cfg, data_dir, run_dir, resume, progress, device, on_step)
        except BaseException:
            if not resume:
                rundir.remove_unfinished(run_dir, created, made_dir)
            raise


def _train_locked(
    cfg: C.RunConfig,
    data_dir: str | Path,
    run_dir: Path,
    resume: bool,
    progress: Callable[[int, int, StepResult, float], None] | None,
    device: torch.device | None,
    on_step: Callable[[int, torch.nn.Module], None] | None = None,
) -> TrainResult:
    """:func:`train` once its lock is held."""
    run = start_run(cfg, data_dir, run_dir, resume, device)
    t = run.cfg.train
    deadline = t.minutes * 60 if t.minutes else None
    last = StepResult(float("nan"), float("nan"), lr_at(run.step, t))
    val_psnr = None
    rate = RayRate()
    run.model.train()
    while run.step < t.iters and (deadline is None or run.clock() < deadline):
        last = advance(run)
        maybe_refit(run)
        rate.add(t.batch_rays)
        if run.step % t.log_every == 0 or run.step == t.iters:
            rundir.append_metrics(
                run.run_dir,
                {
                    "step": run.step,
                    "loss": last.loss,
                    "psnr": last.psnr,
                    "lr": last.lr,
                    "samples_per_ray": last.samples_per_ray,
                    "rays_per_s": rate.take(),
                    "elapsed_s": run.clock(),
                },
            )
        if progress:
            progress(run.step, t.iters, last, run.clock() - run.clock.before)
        if on_step:
            with run.clock.paused():
                on_step(run.step, run.model)
        if t.val_every and run.step % t.val_every == 0:
            val_psnr = validate(run)
        save_due_checkpoints(run)
    if run.step == 0:
        raise EmptyRunError(
            f"{run.run_dir}: the run ended after 0 training steps (the time budget of {t.minutes} "
            "minutes ran out before the first step); nothing was trained, so it is not a run"
        )
    seconds = run.clock()
    run.model.eval()
    if t.val_every and (val_psnr is None or run.step % t.val_every):
        val_psnr = evaluate(run.model, run.val_views, 0, t.val_max_side, t.chunk_rays, run.autocast)
        rundir.append_metrics(
            run.run_dir, {"step": run.step, "val_psnr": val_psnr, "elapsed_s": seconds}
        )
    save_checkpoint(run, rundir.FINAL)
    rundir.write_meta(
        run.run_dir,
        {
            **run.meta,
            "complete": True,
            "steps": run.step,
            "train_seconds": seconds,
            "final_loss": last.loss,
            "final_psnr_linear": last.psnr,
            "val_psnr_linear": val_psnr,
        },
    )
    return TrainResult(run.run_dir, run.step, seconds, last.loss, last.psnr, val_psnr)
