"""Training: a short loop over ``train_step``, ``evaluate`` and ``save_checkpoint``.

Run directory (``RUN_DIR``)::

    config.json          the resolved RunConfig
    meta.json            data path + fingerprint, device/precision decisions, versions, timings
    metrics.jsonl        one JSON object per logged step (loss, psnr, lr, rays/s) and per validation
    checkpoints/         step_0001000.pt ... and final.pt, each written atomically

Resuming restores the weights, the Adam state, the step (hence the learning-rate schedule) and the
state of the random generator that draws ray batches and stratified jitter, so a run that is
killed and resumed ends bit for bit where an uninterrupted run ends (CPU, same thread count).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from pipeline.core.conventions import Pinhole
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_path, package_versions, write_json_atomic, write_text_atomic
from pipeline.core.machine import cpu_has_bf16, machine_info

from . import config as C
from .adaptive import decide, decisions_to_json
from .data import SceneData, Views, _downscale, load_dataset, ray_pool, view_rays
from .fast import FastModel
from .fields import make_field
from .renderer import NerfModel, RayBatch, SceneBox, render_image_rays

log = logging.getLogger(__name__)

RUN_FORMAT = 1


class NonFiniteError(NerflabError, RuntimeError):
    """A loss or gradient became NaN/inf; the step was not applied."""


class RunDirError(NerflabError, ValueError):
    """A run directory is missing, incomplete or from an incompatible version."""


# --------------------------------------------------------------------------------------------
# Device and precision


def pick_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def resolve_precision(precision: str, device: torch.device) -> tuple[str, str]:
    """(``"fp32"`` or ``"bf16"``, reason)."""
    if precision in ("fp32", "bf16"):
        return precision, f"{precision} requested"
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ("bf16", "auto: GPU supports bf16") if ok else ("fp32", "auto: GPU lacks bf16")
    if cpu_has_bf16():
        return "bf16", "auto: CPU has AMX/AVX512-bf16 units (bf16 autocast measured ~2x faster there)"
    return "fp32", "auto: CPU has no bf16 units"


def autocast_factory(precision: str, device: torch.device) -> Callable | None:
    if precision != "bf16":
        return None
    return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)


# --------------------------------------------------------------------------------------------
# Model, checkpoints


def make_model(cfg: C.RunConfig, box, background) -> torch.nn.Module:
    """The model a config describes (paper MLP with coarse/fine networks, or the fast hash grid)."""
    if cfg.field.kind == "hashgrid":
        return FastModel(cfg.field, cfg.sampling, box, tuple(background), cfg.data.background == "learned")
    coarse = make_field(cfg.field)
    fine = make_field(cfg.field) if cfg.sampling.hierarchical else None
    return NerfModel(coarse, fine, box, cfg.sampling, tuple(background))


def build_model(cfg: C.RunConfig, data: SceneData) -> torch.nn.Module:
    return make_model(cfg, data.box, data.background)


def lr_at(step: int, t: C.TrainConfig, seconds: float | None = None) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` at ``lr_decay_steps`` (the paper's schedule), or at the
    end of the ``minutes`` budget with ``lr_schedule = "time"`` (``seconds``: training time so far)."""
    if t.lr_schedule == "time" and t.minutes and seconds is not None:
        frac = min(seconds / (t.minutes * 60.0), 1.0)
    else:
        frac = step / t.lr_decay_steps
    return t.lr * (t.lr_final / t.lr) ** frac


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` to a temporary file, then rename: a checkpoint is never half-written."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def latest_checkpoint(run_dir: Path) -> Path | None:
    d = run_dir / "checkpoints"
    final = d / "final.pt"
    # Periodic checkpoints carry their step in the name; only final.pt has to be opened to read its step.
    steps = {p: int(p.stem.split("_")[1]) for p in d.glob("step_*.pt")}
    if final.exists():
        steps[final] = torch.load(final, map_location="cpu", weights_only=False)["step"]
    return max(steps, key=steps.get) if steps else None


def load_run(run_dir: str | Path, checkpoint: Path | None = None, device: torch.device | None = None):
    """(cfg, model, checkpoint dict, run meta) of a trained run, with clear errors."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise RunDirError(f"{run_dir}: not a nerflab run directory (no config.json)")
    meta = json.loads((run_dir / "meta.json").read_text()) if (run_dir / "meta.json").is_file() else {}
    if meta.get("run_format", RUN_FORMAT) != RUN_FORMAT:
        raise RunDirError(f"{run_dir}: run format {meta.get('run_format')} is not supported by this version "
                          f"(expects {RUN_FORMAT}); retrain")
    cfg = C.from_dict(json.loads((run_dir / "config.json").read_text()))
    ckpt_path = checkpoint or latest_checkpoint(run_dir)
    if ckpt_path is None:
        raise RunDirError(f"{run_dir}: no checkpoint in {run_dir / 'checkpoints'}; train first")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    data_stub = ckpt["scene"]

    box = SceneBox(tuple(data_stub["box_lo"]), tuple(data_stub["box_hi"]))
    model = make_model(cfg, box, data_stub["background"])
    model.load_state_dict(ckpt["model"])
    model.to(device or pick_device()).eval()
    return cfg, model, ckpt, meta


# --------------------------------------------------------------------------------------------
# Steps


@dataclass
class StepResult:
    loss: float
    psnr: float  # of the final (fine) estimate, linear RGB
    lr: float


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


def train_step(model: NerfModel, opt: torch.optim.Optimizer, rays: RayBatch, target: torch.Tensor,
               generator: torch.Generator, lr: float, autocast: Callable | None) -> StepResult:
    """One optimisation step; raises :class:`NonFiniteError` (weights untouched) on NaN/inf."""
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    ctx = autocast() if autocast is not None else contextlib.nullcontext()
    with ctx:
        r = model(rays, generator=generator, train=True)
    mse_f = torch.mean((r.fine.rgb.float() - target) ** 2)
    loss = mse_f
    if r.coarse is not None:
        loss = loss + torch.mean((r.coarse.rgb.float() - target) ** 2)
    if not torch.isfinite(loss):
        raise NonFiniteError(f"loss is {loss.item()} (non-finite); the step was not applied. Check the data for "
                             "NaN pixels or poses, or lower the learning rate")
    loss.backward()
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    if bad:
        opt.zero_grad(set_to_none=True)
        raise NonFiniteError(f"non-finite gradients in {bad[:3]}; the step was not applied")
    opt.step()
    return StepResult(loss.item(), psnr_from_mse(mse_f.item()), lr)


def _small_view(views: Views, i: int, max_side: int) -> tuple[np.ndarray, Pinhole, np.ndarray]:
    cam = views.cams[i]
    k = max(1, math.ceil(max(cam.w, cam.h) / max_side))
    img = _downscale(views.images[i], k)
    small = Pinhole(cam.fl_x / k, cam.fl_y / k, cam.cx / k, cam.cy / k, img.shape[1], img.shape[0])
    return img, small, views.poses[i]


def render_view(model: NerfModel, pose: np.ndarray, cam: Pinhole, chunk: int, autocast=None) -> dict:
    o, d = view_rays(pose, cam)
    dev = model.background.device
    out = render_image_rays(model, o.to(dev), d.to(dev), chunk, autocast)
    return {k: v.cpu() for k, v in out.items()}


def evaluate(model: NerfModel, views: Views, index: int, max_side: int, chunk: int, autocast=None) -> float:
    """PSNR (linear RGB) of one held-out view rendered at most ``max_side`` pixels per side."""
    img, cam, pose = _small_view(views, index, max_side)
    out = render_view(model, pose, cam, chunk, autocast)
    mse = float(torch.mean((out["rgb"] - torch.from_numpy(img)) ** 2))
    return psnr_from_mse(mse)


# --------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    seconds: float
    final_loss: float
    final_psnr: float
    val_psnr: float | None


def _append_jsonl(path: Path, obj: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines after ``step`` (they belong to the part of the run being redone)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln).get("step", 0) <= step]
    write_text_atomic(path, "".join(ln + "\n" for ln in keep))


def train(cfg: C.RunConfig, data_dir: str | Path, run_dir: str | Path, resume: bool = False,
          progress: Callable[[int, int, StepResult, float], None] | None = None,
          device: torch.device | None = None) -> TrainResult:
    """Train ``cfg`` on ``data_dir`` into ``run_dir``; see the module docstring."""
    run_dir = Path(run_dir)
    t = cfg.train
    if t.threads:
        torch.set_num_threads(t.threads)
    device = device or pick_device()
    data = load_dataset(data_dir, cfg.data, splits=("train", "val"))
    decisions = []
    if cfg.adaptive:
        cfg, dec = decide(cfg, data)
        decisions = decisions_to_json(dec)
        for d in dec:
            log.info("decision: %s = %s (%s)", d.name, d.value, d.reason)
    precision, why = resolve_precision(t.precision, device)
    autocast = autocast_factory(precision, device)
    torch.manual_seed(t.seed)
    model = build_model(cfg, data).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=t.lr, eps=t.adam_eps, betas=(0.9, t.adam_beta2))
    gen = torch.Generator(device=device)
    gen.manual_seed(t.seed)
    step = 0
    elapsed_before = 0.0
    ckpt_dir = run_dir / "checkpoints"
    metrics = run_dir / "metrics.jsonl"
    if resume:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise RunDirError(f"{run_dir}: --resume but no checkpoint to resume from")
        state = torch.load(ck, map_location=device, weights_only=False)
        if state["data_fingerprint"] != data.fingerprint:
            raise RunDirError(f"{run_dir}: checkpoint was trained on different data "
                              f"({state['data_fingerprint']} != {data.fingerprint})")
        saved = C.from_dict(json.loads((run_dir / "config.json").read_text()))
        if (saved.field, saved.sampling, saved.data) != (cfg.field, cfg.sampling, cfg.data):
            raise RunDirError(f"{run_dir}: --resume with a different model/sampling/data config than the run's config.json")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"].cpu() if device.type == "cpu" else state["generator"])
        torch.set_rng_state(state["torch_rng"])
        step = state["step"]
        elapsed_before = state.get("elapsed_s", 0.0)
        _truncate_metrics(metrics, step)
        log.info("resumed %s at step %d", ck, step)
    else:
        if (run_dir / "config.json").exists() and latest_checkpoint(run_dir) is not None:
            raise RunDirError(f"{run_dir}: already holds a trained run; use --resume to continue it "
                              "or choose another --out")
        run_dir.mkdir(parents=True, exist_ok=True)
        metrics.unlink(missing_ok=True)
    write_json_atomic(run_dir / "config.json", C.to_dict(cfg))
    meta = {
        "stage": "train", "run_format": RUN_FORMAT, "complete": False,
        "data_dir": str(Path(data_dir).resolve()), "data_fingerprint": data.fingerprint, "layout": data.layout,
        "image_size": [data.splits["train"].cams[0].w, data.splits["train"].cams[0].h],
        "n_train_images": len(data.splits["train"]), "downscale": cfg.data.downscale,
        "device": str(device), "precision": precision, "precision_reason": why,
        "torch_threads": torch.get_num_threads(), "background": data.background,
        "box": {"lo": data.box.lo, "hi": data.box.hi},
        "n_params": sum(p.numel() for p in model.parameters()),
        "preset": cfg.preset, "decisions": decisions,
        "versions": package_versions(), "machine": machine_info(),
    }
    write_json_atomic(run_dir / "meta.json", meta)
    log.info("precision: %s (%s); device %s, %d threads", precision, why, device, torch.get_num_threads())

    origins, dirs, rgb = (x.to(device) for x in ray_pool(data.splits["train"]))
    n_pool = origins.shape[0]
    val_views = data.splits.get("val")
    if val_views is None or not len(val_views):
        val_views = data.splits["train"]
    scene_stub = {"box_lo": list(data.box.lo), "box_hi": list(data.box.hi), "background": list(data.background)}

    def snapshot(final: bool, name: str | None = None) -> None:
        state = {"step": step, "model": model.state_dict(), "optimizer": opt.state_dict(),
                 "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
                 "data_fingerprint": data.fingerprint, "config": C.to_dict(cfg), "scene": scene_stub,
                 "elapsed_s": clock()}
        save_checkpoint(ckpt_dir / (name or ("final.pt" if final else f"step_{step:07d}.pt")), state)
        if not final and name is None:
            old = sorted(ckpt_dir.glob("step_*.pt"))[: -t.keep_checkpoints]
            for p in old:
                p.unlink(missing_ok=True)

    t0 = time.perf_counter()
    overhead = [0.0]  # seconds spent validating and checkpointing: not training time

    def clock() -> float:
        """Training seconds so far (this and earlier sessions), validation and checkpoints excluded."""
        return elapsed_before + time.perf_counter() - t0 - overhead[0]

    deadline = t.minutes * 60 if t.minutes else None
    last = StepResult(float("nan"), float("nan"), lr_at(step, t))
    val_psnr = None
    pending_times = sorted(x for x in t.ckpt_at_seconds if x > elapsed_before)
    window_t, window_rays = time.perf_counter(), 0
    model.train()
    while step < t.iters and (deadline is None or clock() < deadline):
        if hasattr(model, "before_step"):
            model.before_step(step, gen)
        idx = torch.randint(0, n_pool, (t.batch_rays,), generator=gen, device=device)
        last = train_step(model, opt, RayBatch(origins[idx], dirs[idx]), rgb[idx], gen, lr_at(step, t, clock()), autocast)
        step += 1
        window_rays += t.batch_rays
        if step % t.log_every == 0 or step == t.iters:
            now = time.perf_counter()
            rps = window_rays / max(now - window_t, 1e-9)
            window_t, window_rays = now, 0
            _append_jsonl(metrics, {"step": step, "loss": last.loss, "psnr": last.psnr, "lr": last.lr,
                                    "rays_per_s": rps, "elapsed_s": clock()})
        if progress:
            progress(step, t.iters, last, clock() - elapsed_before)
        if t.val_every and step % t.val_every == 0:
            o0 = time.perf_counter()
            model.eval()
            val_psnr = evaluate(model, val_views, 0, t.val_max_side, t.chunk_rays, autocast)
            model.train()
            overhead[0] += time.perf_counter() - o0
            _append_jsonl(metrics, {"step": step, "val_psnr": val_psnr, "elapsed_s": clock()})
        o0 = time.perf_counter()
        if t.ckpt_every and step % t.ckpt_every == 0:
            snapshot(final=False)
        while pending_times and clock() >= pending_times[0]:
            snapshot(final=False, name=f"time_{pending_times.pop(0):07.1f}s.pt")
        overhead[0] += time.perf_counter() - o0
    seconds = clock()
    model.eval()
    if t.val_every and (val_psnr is None or step % t.val_every):
        val_psnr = evaluate(model, val_views, 0, t.val_max_side, t.chunk_rays, autocast)
        _append_jsonl(metrics, {"step": step, "val_psnr": val_psnr, "elapsed_s": seconds})
    snapshot(final=True)
    meta.update({"complete": True, "steps": step, "train_seconds": seconds, "final_loss": last.loss,
                 "final_psnr_linear": last.psnr, "val_psnr_linear": val_psnr})
    write_json_atomic(run_dir / "meta.json", meta)
    return TrainResult(run_dir, step, seconds, last.loss, last.psnr, val_psnr)
