"""The run directory: what ``nerflab train`` writes and ``render``, ``eval`` and ``--resume`` read.

Layout (``RUN_DIR``)::

    config.json          the resolved RunConfig (nerf.config.to_dict)
    meta.json            data path + fingerprint, device/precision decisions, versions, timings
    metrics.jsonl        one JSON object per logged step (loss, psnr, lr, rays/s) and per validation
    checkpoints/         step_0001000.pt ... (periodic), time_00060.0s.pt ... (at training times),
                         final.pt; each written atomically

A checkpoint is a dict: ``step``, ``model`` and ``optimizer`` state, the ``generator`` and
``torch_rng`` states, ``data_fingerprint``, ``config``, ``scene`` (box and background, enough to
rebuild the model without the dataset) and ``elapsed_s`` (training seconds so far).
``meta.json``'s ``run_format`` says which layout wrote the directory; only :data:`RUN_FORMAT` is read.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_path, write_json_atomic, write_text_atomic

from . import config as C
from .model import make_model
from .precision import pick_device
from .renderer import SceneBox

RUN_FORMAT = 1
CONFIG = "config.json"
META = "meta.json"
METRICS = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
FINAL = "final.pt"


class RunDirError(NerflabError, ValueError):
    """A run directory is missing, incomplete or from an incompatible version."""


class RunExistsError(RunDirError):
    """The run directory already holds a trained run (resuming continues it)."""


# --------------------------------------------------------------------------------------------
# config.json and meta.json


def _read_json(path: Path) -> dict:
    """A run file's JSON object; unreadable or damaged files are a :class:`RunDirError` naming them."""
    try:
        obj = json.loads(path.read_text())
    except OSError as e:
        raise RunDirError(f"{path}: cannot read: {e}") from e
    except ValueError as e:
        raise RunDirError(f"{path}: damaged (not valid JSON: {e}); retrain, or restore the file") from e
    if not isinstance(obj, dict):
        raise RunDirError(f"{path}: damaged (a JSON object was expected, got {type(obj).__name__})")
    return obj


def has_config(run_dir: Path) -> bool:
    return (Path(run_dir) / CONFIG).is_file()


def read_config(run_dir: Path) -> C.RunConfig:
    """The run's config.json (strictly parsed; old flat field tables are read too)."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise RunDirError(f"{run_dir}: not a nerflab run directory (no {CONFIG})")
    return C.from_dict(_read_json(path), where=str(path))


def write_config(run_dir: Path, cfg: C.RunConfig) -> None:
    write_json_atomic(Path(run_dir) / CONFIG, C.to_dict(cfg))


def read_meta(run_dir: Path) -> dict:
    """meta.json, or ``{}`` where the run has none; a run format other than ours is an error."""
    path = Path(run_dir) / META
    meta = _read_json(path) if path.is_file() else {}
    if meta.get("run_format", RUN_FORMAT) != RUN_FORMAT:
        raise RunDirError(f"{run_dir}: run format {meta.get('run_format')} is not supported by this version "
                          f"(expects {RUN_FORMAT}); retrain")
    return meta


def write_meta(run_dir: Path, meta: dict) -> None:
    write_json_atomic(Path(run_dir) / META, meta)


# --------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINTS


def periodic_checkpoint_name(step: int) -> str:
    return f"step_{step:07d}.pt"


def timed_checkpoint_name(seconds: float) -> str:
    return f"time_{seconds:07.1f}s.pt"


def write_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` to a temporary file, then rename: a checkpoint is never half-written."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` periodic checkpoints (``keep = 0`` deletes none)."""
    for p in sorted(checkpoint_dir(run_dir).glob("step_*.pt"))[: -keep]:
        p.unlink(missing_ok=True)


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict:
    return torch.load(path, map_location=device, weights_only=False)


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The periodic or final checkpoint with the highest step (None if there is none)."""
    d = checkpoint_dir(run_dir)
    final = d / FINAL
    # Periodic checkpoints carry their step in the name; only final.pt has to be opened to read its step.
    steps = {p: int(p.stem.split("_")[1]) for p in d.glob("step_*.pt")}
    if final.exists():
        steps[final] = load_checkpoint(final)["step"]
    return max(steps, key=steps.get) if steps else None


# --------------------------------------------------------------------------------------------
# metrics.jsonl


def metrics_path(run_dir: Path) -> Path:
    return Path(run_dir) / METRICS


def append_metrics(run_dir: Path, record: dict) -> None:
    with open(metrics_path(run_dir), "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_metrics(run_dir: Path, step: int) -> None:
    """Drop metric lines after ``step`` (they belong to the part of the run being redone)."""
    path = metrics_path(run_dir)
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if (rec := _metric_record(ln)) and rec.get("step", 0) <= step]
    write_text_atomic(path, "".join(ln + "\n" for ln in keep))


def _metric_record(line: str) -> dict | None:
    """One metrics.jsonl line, or None for a blank or half-written one (a run killed mid-write)."""
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    return rec if isinstance(rec, dict) else None


def clear_metrics(run_dir: Path) -> None:
    metrics_path(run_dir).unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# A trained run


def load_run(run_dir: str | Path, checkpoint: Path | None = None, device: torch.device | None = None):
    """``(cfg, model, checkpoint dict, run meta)`` of a trained run (model in eval mode on ``device``),
    with clear errors."""
    run_dir = Path(run_dir)
    if not has_config(run_dir):
        raise RunDirError(f"{run_dir}: not a nerflab run directory (no {CONFIG})")
    meta = read_meta(run_dir)
    cfg = read_config(run_dir)
    ckpt_path = checkpoint or latest_checkpoint(run_dir)
    if ckpt_path is None:
        raise RunDirError(f"{run_dir}: no checkpoint in {checkpoint_dir(run_dir)}; train first")
    ckpt = load_checkpoint(ckpt_path)
    scene = ckpt["scene"]
    box = SceneBox(tuple(scene["box_lo"]), tuple(scene["box_hi"]))
    model = make_model(cfg, box, scene["background"])
    model.load_state_dict(ckpt["model"])
    model.to(device or pick_device()).eval()
    return cfg, model, ckpt, meta
