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

What a run that cannot train leaves behind: a config whose settings make an empty run
(``iters < 1``, ``minutes <= 0``, ``batch_rays < 1``) is refused before anything is written
(:func:`check_train_config`), and a run that ends after 0 steps (a time budget shorter than one
step) is an :class:`EmptyRunError`, never ``complete: true``. A new run that fails before its first
checkpoint removes the run files it created (:func:`nerf.engine.rundir.remove_unfinished`): without
a checkpoint there is nothing to render, evaluate or resume, so its config.json and meta.json must
not make the directory look like a run. A failed ``resume`` removes nothing. SIGINT or SIGTERM
during the loop ends the step under way, saves its checkpoint and raises
:class:`~pipeline.core.errors.Interrupted` (the lock released): resuming loses no step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from nerf import config as C
from nerf.adaptive.refit import maybe_refit
from nerf.adaptive.resolve import resolve_config
from nerf.adaptive.rules import contraction
from nerf.components.appearance import AppearanceTransforms
from nerf.data.loader import SceneData, Views, load_dataset
from nerf.data.sparse_depth import SparseDepth, sparse_depth
from nerf.engine import rundir
from nerf.engine.budget import PACE_AT_STEP, PACE_FROM_STEP, capped_schedule, check_step_memory
from nerf.engine.optim import build_appearance, build_optimiser
from nerf.engine.precision import autocast_factory, pick_device, resolve_precision
from nerf.engine.raypool import build_depth_pool, build_pool
from nerf.engine.rundir import CARRIED_DECISIONS, RunDirError, RunExistsError
from nerf.engine.session import RayRate, RefitState, Run, TrainClock, stop_signals_held
from nerf.engine.step import StepResult, evaluate, lr_at, train_step
from nerf.kernels import extensions as kernels
from nerf.models.base import TrainingCallback, run_callbacks
from nerf.models.registry import make_model, model_kind
from nerf.types import RayBatch, SceneBox
from pipeline.core.errors import ConfigError, Interrupted, NerflabError
from pipeline.core.fsutil import directory_lock, package_versions, refuse_non_directory
from pipeline.core.machine import machine_info

log = logging.getLogger(__name__)


class EmptyRunError(NerflabError, RuntimeError):
    """A run ended without a single training step (it is not marked complete)."""


def check_train_config(t: C.TrainConfig) -> None:
    """Refuse settings that make a run of no steps or of empty batches (:class:`ConfigError`)."""
    if t.iters < 1:
        raise ConfigError(
            f"train.iters must be 1 or more (a run of {t.iters} steps trains nothing), "
            f"got {t.iters}"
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


# --------------------------------------------------------------------------------------------
# Setting up


def build_model(cfg: C.RunConfig, data: SceneData) -> torch.nn.Module:
    return make_model(cfg, data.box, data.background)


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
    """Restore the latest valid checkpoint (``found``:
    :func:`nerf.engine.rundir.load_latest_checkpoint`'s answer) into ``model``, ``opt``, ``gen`` and
    torch's RNG; returns ``(step, training seconds before)``."""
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
    """``data`` with the box the run was trained in (a checkpoint's ``scene``): the loader's choice
    may have changed since (a newer rule, a dataset from elsewhere), the weights' frame has not."""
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
    """Load the data, decide, build (or restore) the model and optimiser; write config.json and
    meta.json."""
    t0 = time.perf_counter()
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    device = device or pick_device()
    # a first build compiles the kernels: before the probe and the clock, and outside the setup
    # that the time cap covers (docs/results/nerf-modules.md#nerfkernelsextensions)
    built = kernels.prepare(device) if model_kind(cfg).fused_kernels else 0.0
    data = load_dataset(data_dir, cfg.data, splits=("train", "val"))
    auto_scale = cfg.data.downscale == 0  # the factor chosen is the run's (config.json, refits)
    if auto_scale:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, downscale=data.downscale))
    if len(data.splits["train"]) == 1:
        log.warning(
            "%s: a single training view (%s): one view cannot constrain the geometry (any depth "
            "explains it); novel views will be wrong. Train on many views around the object",
            data.root,
            data.splits["train"].names[0],
        )
    base_cfg, refit, earlier = cfg, RefitState(), []
    # read once, used twice
    found = rundir.load_latest_checkpoint(run_dir, device) if resume else None
    if found is not None:
        state = found[1]
        data = with_checkpoint_box(data, state["scene"])
        refit = RefitState.from_json(state.get("refit"))
        with contextlib.suppress(RunDirError):
            earlier = rundir.read_meta(run_dir).get("decisions", [])
    cfg, depth, depth_decision = decide_sparse_depth(cfg, data)
    cfg, decisions = resolve_config(cfg, data, earlier, depth)
    if auto_scale:
        decisions.insert(
            0, {"name": "downscale", "value": data.downscale, "reason": data.downscale_reason}
        )
    decisions += [d for d in earlier if d.get("name") in CARRIED_DECISIONS]
    # a box refit re-decides from base_cfg: the depth stays as decided here
    base_cfg = C.replace(base_cfg, train={"sparse_depth": cfg.train.sparse_depth})
    if depth_decision is not None:
        d = depth_decision
        decisions = [e for e in decisions if e.get("name") != "sparse_depth"] + [d]
        log.info("decision: %s = %s (%s)", d["name"], d["value"], d["reason"])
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
    if appearance is not None and data.coarser.get("train"):
        raise ConfigError(
            f"{data.root}: per-image appearance (data.appearance on) with multi-scale training "
            "views is not supported: the same photo at several scales would get several transforms"
        )
    rays = build_pool(data.at_all_scales("train")).to(device)
    val = data.splits.get("val")
    run = Run(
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
        last_saved=(step, found[0].name) if found is not None else None,
        clock=TrainClock(before),
        depth_rays=_depth_pool(depth, data, device),
        setup_seconds=time.perf_counter() - t0 - built,
    )  # last: setting up is not training time
    # the box refit watches the occupancy after every step (nerf.adaptive.refit)
    run.extra_callbacks.append(TrainingCallback("after_step", lambda step: maybe_refit(run)))
    return run


def decide_sparse_depth(
    cfg: C.RunConfig, data: SceneData
) -> tuple[C.RunConfig, SparseDepth | None, dict | None]:
    """``train.sparse_depth`` resolved to on/off (module :mod:`nerf.data.sparse_depth`): auto is on
    for a contracted scene (no silhouettes: :func:`nerf.adaptive.rules.contraction`) whose SfM
    model matches its cameras; the depth, and the decision as JSON (None
    for a model without the term)."""
    asked = cfg.train.sparse_depth
    if not model_kind(cfg).unbounded or asked == "off":
        off = dataclasses.replace(cfg.train, sparse_depth="off")
        return dataclasses.replace(cfg, train=off), None, None
    if asked == "auto" and not contraction(cfg, data)[0]:
        off = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, sparse_depth="off"))
        why = "an object against transparency: its silhouettes carve the space in front of it"
        return off, None, {"name": "sparse_depth", "value": False, "reason": why}
    depth, why = sparse_depth(data)
    if depth is None and asked == "on":
        raise ConfigError(f"{data.root}: train.sparse_depth is on, but {why}")
    on = "on" if depth is not None else "off"
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, sparse_depth=on))
    if depth is not None:
        why += f"; {cfg.train.sparse_depth_rays} a step, weight {cfg.train.sparse_depth_weight:g}"
    return cfg, depth, {"name": "sparse_depth", "value": on == "on", "reason": why}


def _depth_pool(depth: SparseDepth | None, data: SceneData, device: torch.device):
    """The training split's sparse-depth rays on ``device`` (None without any)."""
    pool = None if depth is None else build_depth_pool(depth, data.splits["train"])
    return None if pool is None else pool.to(device)


def _pixels_per_image(views: Views) -> int:
    """Pixels of each training image (the loader refuses a split of mixed sizes)."""
    return int(views.images.shape[1] * views.images.shape[2]) if len(views) else 1


# --------------------------------------------------------------------------------------------
# What the loop calls


def advance(run: Run) -> StepResult:
    """One step on a random batch of the training pool (after the model's per-step maintenance)."""
    t = run.cfg.train
    run_callbacks(run.callbacks(), "before_step", run.step)
    pool = run.rays
    idx = pool.draw(t.batch_rays, run.gen)
    # the pool is image-major
    ids = idx // run.pixels_per_image if run.appearance is not None else None
    res = train_step(
        run.model,
        run.opt,
        RayBatch(pool.origins[idx], pool.dirs[idx], pool.radii[idx]),
        pool.rgb[idx],
        run.gen,
        lr_at(run.step, t, run.clock()),
        run.autocast,
        run.appearance,
        ids,
        run.cfg.data.appearance_reg,
        t.loss_space,
        t.chroma_weight,
        None if run.depth_rays is None else run.depth_rays.batch(t.sparse_depth_rays, run.gen),
        t.sparse_depth_weight,
    )
    run.step += 1
    return res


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
    run.last_saved = (run.step, name)


def save_due_checkpoints(run: Run) -> None:
    """The periodic checkpoint (older ones pruned) and those at training times passed (not training
    time)."""
    t = run.cfg.train
    with run.clock.paused():
        if t.ckpt_every and run.step % t.ckpt_every == 0:
            save_checkpoint(run, rundir.periodic_checkpoint_name(run.step))
            rundir.prune_checkpoints(run.run_dir, t.keep_checkpoints)
        while run.pending_times and run.clock() >= run.pending_times[0]:
            save_checkpoint(run, rundir.timed_checkpoint_name(run.pending_times.pop(0)))


def stop_on_signal(run: Run, signum: int) -> None:
    """Save the checkpoint of the step just done (unless one holds it already), then raise
    :class:`~pipeline.core.errors.Interrupted` naming it: resuming continues from that step."""
    if run.step > 0 and (run.last_saved is None or run.last_saved[0] != run.step):
        with run.clock.paused():
            save_checkpoint(run, rundir.periodic_checkpoint_name(run.step))
            rundir.prune_checkpoints(run.run_dir, run.cfg.train.keep_checkpoints)
    if run.last_saved is None:
        raise Interrupted(signum, f"{run.run_dir}: stopped before its first step; nothing trained")
    raise Interrupted(
        signum,
        f"{run.run_dir}: stopped at step {run.step} of {run.cfg.train.iters}; checkpoint "
        f"{run.last_saved[1]} holds it, and resuming continues from there",
    )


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
    """Train ``cfg`` on ``data_dir`` into ``run_dir`` (see :mod:`nerf.engine.rundir` for what it
    writes); ``progress(step, iters, last step, seconds this session)`` is called after every step,
    and so is ``on_step(step, model)`` (the live model: copy it to keep it; its time is not training
    time).

    Holds the run directory's lock throughout (a second writer gets a
    :class:`~pipeline.core.fsutil.LockedError` at once); SIGINT and SIGTERM stop it at the end of
    a step with its checkpoint (:func:`stop_on_signal`); refuses a config of no steps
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
    timed = run.step <= PACE_FROM_STEP  # this session sees the steps that set the pace
    pace_from = 0.0
    with stop_signals_held() as stop:
        while stop.signum is None and run.step < t.iters and not _past(run, deadline):
            last, val_psnr = _loop_step(run, rate, progress, on_step, val_psnr)
            if timed and run.step == PACE_FROM_STEP:
                pace_from = run.clock()
            elif timed and run.step == PACE_AT_STEP:
                decide_schedule(run, pace_from)
                t = run.cfg.train
                deadline = t.minutes * 60 if t.minutes else None
        if stop.signum is not None:
            stop_on_signal(run, stop.signum)
    return _finish(run, last, val_psnr)


def decide_schedule(run: Run, pace_from: float) -> None:
    """The ``schedule`` decision at :data:`~nerf.engine.budget.PACE_AT_STEP`
    (:func:`~nerf.engine.budget.capped_schedule`): a capped schedule replaces the run's (and the
    refit's base) config, and config.json; the decision goes into meta.json and the log."""
    t, decision = capped_schedule(run.cfg.train, pace_from, run.clock(), run.setup_seconds)
    log.info("decision: schedule = %s (%s)", decision["value"], decision["reason"])
    if t is not run.cfg.train:
        run.cfg = dataclasses.replace(run.cfg, train=t)
        if run.base_cfg is not None:
            run.base_cfg = dataclasses.replace(run.base_cfg, train=t)
        rundir.write_config(run.run_dir, run.cfg)
    run.meta = {**run.meta, "decisions": [*run.meta.get("decisions", []), decision]}
    rundir.write_meta(run.run_dir, run.meta)


def _past(run: Run, deadline: float | None) -> bool:
    return deadline is not None and run.clock() >= deadline


def _loop_step(
    run: Run,
    rate: RayRate,
    progress: Callable[[int, int, StepResult, float], None] | None,
    on_step: Callable[[int, torch.nn.Module], None] | None,
    val_psnr: float | None,
) -> tuple[StepResult, float | None]:
    """One turn of the loop: a step, its metrics, hooks, validation and due checkpoints; the
    step's result and the latest validation PSNR."""
    t = run.cfg.train
    last = advance(run)
    run_callbacks(run.callbacks(), "after_step", run.step)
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
    return last, val_psnr


def _finish(run: Run, last: StepResult, val_psnr: float | None) -> TrainResult:
    """After the loop: the final validation, final.pt and the complete meta.json."""
    t = run.cfg.train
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
