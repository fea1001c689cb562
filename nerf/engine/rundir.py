"""The run directory: what ``nerflab train`` writes and ``render``, ``eval`` and ``--resume`` read.

Layout (``RUN_DIR``)::

    config.json          the resolved RunConfig (nerf.config.to_dict)
    meta.json            data path + fingerprint, device/precision decisions, versions, timings
    metrics.jsonl        one JSON object per logged step (loss, psnr, lr, rays/s) and per validation
    checkpoints/         step_0001000.pt ... (periodic), time_00060.0s.pt ... (at training times),
                         final.pt; each written atomically

A checkpoint is a dict: ``step``, ``model`` and ``optimizer`` state, the ``generator`` and
``torch_rng`` states, ``data_fingerprint``, ``config``, ``scene`` (box and background, enough to
rebuild the model without the dataset) and ``elapsed_s`` (training seconds so far); a run that
learns per-image appearance also holds ``appearance`` (the transforms' state,
:mod:`nerf.components.appearance`), which ``--resume`` restores and render and eval do not read
(novel views use identity). ``meta.json``'s ``run_format`` says which layout wrote the directory;
only :data:`RUN_FORMAT` is read.

Every checkpoint is checked when it is loaded (:func:`load_checkpoint`: it unpickles, and holds
:data:`CHECKPOINT_KEYS`). :func:`latest_checkpoint` takes the newest checkpoint that passes: a
damaged one (truncated, empty, garbage) is named in a warning and the one before it is used; only
when none passes is the run directory an error, naming every damaged file.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path

import torch

from nerf import config as C
from nerf.engine.precision import pick_device
from nerf.models.registry import make_model
from nerf.types import SceneBox
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    atomic_path,
    open_no_follow,
    read_json_object,
    remove_dead_leftovers,
    user_os_error,
    write_json_atomic,
    write_text_atomic,
)

RUN_FORMAT = 1
CONFIG = "config.json"
META = "meta.json"
METRICS = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
FINAL = "final.pt"
CHECKPOINT_KEYS = ("step", "model", "scene")  # what render, eval and resume read from each one
# decisions taken while training (not by the rules before it): meta.json keeps them through a
# resume and a box refit, which decide the rest again
CARRIED_DECISIONS = ("box_refit", "schedule", "sparse_depth")

log = logging.getLogger(__name__)


class RunDirError(NerflabError, ValueError):
    """A run directory is missing, incomplete or from an incompatible version."""


class RunExistsError(RunDirError):
    """The run directory already holds a trained run (resuming continues it)."""


class CheckpointError(RunDirError):
    """A checkpoint file cannot be read or is not a checkpoint (truncated, empty, garbage)."""


# --------------------------------------------------------------------------------------------
# config.json and meta.json


def _read_json(path: Path) -> dict:
    """A run file's JSON object; unreadable or damaged files are a :class:`RunDirError` naming
    them."""
    return read_json_object(path, RunDirError, "retrain, or restore the file")


def has_config(run_dir: Path) -> bool:
    return (Path(run_dir) / CONFIG).is_file()


def read_config(run_dir: Path) -> C.RunConfig:
    """The run's config.json (strictly parsed; flat field tables of older runs are read too,
    docs/decisions.md#nerf-legacy-config-files)."""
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
        raise RunDirError(
            f"{run_dir}: run format {meta.get('run_format')} is not supported by this version "
            f"(expects {RUN_FORMAT}); retrain"
        )
    return meta


def write_meta(run_dir: Path, meta: dict) -> None:
    write_json_atomic(Path(run_dir) / META, meta)


# --------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINTS


def final_checkpoint(run_dir: Path) -> Path:
    """Where a finished run keeps its final checkpoint (it exists once the run is complete)."""
    return checkpoint_dir(run_dir) / FINAL


def periodic_checkpoint_name(step: int) -> str:
    return f"step_{step:07d}.pt"


def timed_checkpoint_name(seconds: float) -> str:
    return f"time_{seconds:07.1f}s.pt"


def write_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` to a temporary file, then rename: a checkpoint is never half-written.

    The temporaries that writers which died left beside any checkpoint are removed first
    (:func:`remove_checkpoint_leftovers`). A full disk (or quota) is a
    :class:`~pipeline.core.fsutil.DiskFullError` naming the checkpoint and the space left; the
    temporary is removed and the earlier checkpoints stay as they were.
    """
    path = Path(path)
    remove_checkpoint_leftovers(path.parent)
    try:
        with atomic_path(path) as tmp:
            # through a file object: a full disk is then the OSError (ENOSPC) it is, where torch
            # writing to a path says only "unexpected pos"; O_NOFOLLOW: never through a link
            with os.fdopen(open_no_follow(tmp, path, os.O_WRONLY | os.O_TRUNC), "wb") as f:
                torch.save(state, f)
    except OSError as e:
        error = user_os_error(e, path)
        if error is None:
            raise
        raise type(error)(
            f"checkpoint not written: {error}; any earlier checkpoint of {path.parent.parent} is "
            "intact, and resuming continues from the newest"
        ) from e


# ``.NAME.PID-HOST.RAND.tmp`` (pipeline.core.fsutil.atomic_path) of a checkpoint NAME
_CHECKPOINT_TEMP = re.compile(r"^\.(?P<name>.+\.pt)\.(?:\d+-[0-9a-f]{8}\.)?[a-z0-9_]{8}\.tmp$")


def remove_checkpoint_leftovers(ckpt_dir: Path) -> list[Path]:
    """Remove the half-written checkpoint temporaries of dead writers in ``ckpt_dir``; the paths
    removed.

    A killed writer's temporary of ``step_0000400.pt`` would otherwise stay until that very name is
    written again, which never happens once the run is past it. Live writers' temporaries (and other
    hosts') are kept (:func:`pipeline.core.fsutil.remove_dead_leftovers`).
    """
    try:
        names = {
            m["name"] for p in Path(ckpt_dir).iterdir() if (m := _CHECKPOINT_TEMP.match(p.name))
        }
    except OSError:
        return []
    return [p for n in sorted(names) for p in remove_dead_leftovers(Path(ckpt_dir) / n)]


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` periodic checkpoints (``keep = 0`` deletes none)."""
    for p in sorted(checkpoint_dir(run_dir).glob("step_*.pt"))[:-keep]:
        p.unlink(missing_ok=True)


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict:
    """The checkpoint at ``path``, checked: a :class:`CheckpointError` naming the file when it
    cannot be unpickled (truncated, empty, garbage) or lacks any of :data:`CHECKPOINT_KEYS`."""
    path = Path(path)
    try:
        state = torch.load(path, map_location=device, weights_only=False)
    except FileNotFoundError as e:
        raise CheckpointError(f"{path}: checkpoint not found") from e
    # torch raises RuntimeError, EOFError, UnpicklingError, ... for damaged files
    except Exception as e:
        size = path.stat().st_size if path.exists() else 0
        # torch appends a paragraph of advice
        detail = (str(e).splitlines() or ["no detail"])[0].split(". ")[0]
        raise CheckpointError(
            f"{path}: damaged checkpoint ({size} bytes; cannot be read: "
            f"{type(e).__name__}: {detail})"
        ) from e
    if not isinstance(state, dict):
        raise CheckpointError(
            f"{path}: damaged checkpoint (a dict was expected, got {type(state).__name__})"
        )
    missing = [k for k in CHECKPOINT_KEYS if k not in state]
    if missing or not isinstance(state["step"], int):
        raise CheckpointError(
            f"{path}: damaged checkpoint (missing {missing})"
            if missing
            else f"{path}: damaged checkpoint (step is {state['step']!r}, not an integer)"
        )
    return state


def load_latest_checkpoint(
    run_dir: Path, device: torch.device | str = "cpu"
) -> tuple[Path, dict] | None:
    """``(path, state)`` of the valid periodic or final checkpoint with the highest step (final.pt
    on a tie); None when the run has no checkpoint at all.

    Candidates are opened newest first; a damaged one is logged (a warning naming it) and skipped.
    Raises :class:`RunDirError` naming the run directory and every damaged file when checkpoints
    exist and none of them can be read.
    """
    d = checkpoint_dir(run_dir)
    final = d / FINAL
    # Periodic checkpoints carry their step in the name; only final.pt has to be opened to read its
    # step.
    periodic = sorted(d.glob("step_*.pt"), key=lambda p: int(p.stem.split("_")[1]), reverse=True)
    damaged: list[CheckpointError] = []
    best: tuple[Path, dict] | None = None
    for p in ([final] if final.exists() else []) + periodic:
        if best is not None and p != final and int(p.stem.split("_")[1]) <= best[1]["step"]:
            break  # final.pt is at least as new as every periodic checkpoint left
        try:
            state = load_checkpoint(p, device)
        except CheckpointError as e:
            log.warning("%s; skipped, looking for an earlier valid checkpoint", e)
            damaged.append(e)
            continue
        if best is None or state["step"] > best[1]["step"]:
            best = (p, state)
        if p != final:
            break  # the newest valid periodic checkpoint: older ones cannot beat it
    if best is None and damaged:
        raise RunDirError(
            f"{run_dir}: no valid checkpoint; damaged: "
            + "; ".join(map(str, damaged))
            + "; retrain, or restore the files"
        )
    return best


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The valid periodic or final checkpoint with the highest step (None if there is none);
    see :func:`load_latest_checkpoint`."""
    found = load_latest_checkpoint(run_dir)
    return found[0] if found else None


def has_checkpoint_files(run_dir: Path) -> bool:
    """Whether ``checkpoints/`` holds any ``*.pt`` file (valid or not)."""
    return any(checkpoint_dir(run_dir).glob("*.pt"))


def remove_unfinished(run_dir: Path, created: set[str], made_dir: bool) -> list[Path]:
    """After a new run failed before its first checkpoint: remove the run files it ``created``
    (names of config.json, meta.json, metrics.jsonl, checkpoints that did not exist before it
    started), then ``run_dir`` itself when ``made_dir`` and it is empty; the paths removed.

    Without a checkpoint there is nothing to render, evaluate or resume, so a config.json and a
    meta.json must not make the directory look like a run. Nothing is removed once any checkpoint
    file exists (the run can be resumed), and nothing that was there before the run started.
    """
    run_dir = Path(run_dir)
    if has_checkpoint_files(run_dir):
        return []
    removed = []
    for name in (CONFIG, META, METRICS):
        if name in created and (run_dir / name).is_file():
            (run_dir / name).unlink()
            removed.append(run_dir / name)
    for d in ([checkpoint_dir(run_dir)] if CHECKPOINTS in created else []) + (
        [run_dir] if made_dir else []
    ):
        try:
            d.rmdir()  # only when empty
            removed.append(d)
        except OSError:
            pass
    if removed:
        log.info(
            "%s: the run failed before its first checkpoint; removed what it had written: %s",
            run_dir,
            ", ".join(p.name for p in removed),
        )
    return removed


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
    keep = [
        ln
        for ln in path.read_text().splitlines()
        if (rec := _metric_record(ln)) and rec.get("step", 0) <= step
    ]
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


def incomplete_reason(run_dir: Path) -> str | None:
    """Why ``run_dir`` is not a complete run (None when it is: meta.json says ``complete`` and
    final.pt exists), and what to do about it.

    The same rule as eval's: a run killed while training, or a resume that was interrupted (its
    meta.json says incomplete while the final.pt of an earlier, shorter run remains), is not used
    until it is resumed to the end.
    """
    run_dir = Path(run_dir)
    meta = read_meta(run_dir) if (run_dir / META).is_file() else {}
    if meta.get("complete") is True and final_checkpoint(run_dir).is_file():
        return None
    if not has_checkpoint_files(run_dir):
        return (
            "it stopped before its first checkpoint, so there is nothing to resume: train it "
            "again into this directory"
        )
    return "resume it to the end before using it"


def require_complete(run_dir: Path) -> None:
    """Refuse (:class:`RunDirError`) a run that is not complete (:func:`incomplete_reason`)."""
    why = incomplete_reason(run_dir)
    if why is not None:
        raise RunDirError(
            f"{run_dir}: the training run is incomplete (killed, still running, or a resume that "
            f"did not finish; meta.json does not say complete); {why}"
        )


def load_run(
    run_dir: str | Path, checkpoint: Path | None = None, device: torch.device | None = None
):
    """``(cfg, model, checkpoint dict, run meta)`` of a trained run (model in eval mode on
    ``device``), with clear errors."""
    run_dir = Path(run_dir)
    if not has_config(run_dir):
        raise RunDirError(f"{run_dir}: not a nerflab run directory (no {CONFIG})")
    meta = read_meta(run_dir)
    cfg = read_config(run_dir)
    found = (
        (checkpoint, load_checkpoint(checkpoint))
        if checkpoint is not None
        else load_latest_checkpoint(run_dir)
    )
    if found is None:
        raise RunDirError(f"{run_dir}: no checkpoint in {checkpoint_dir(run_dir)}; train first")
    ckpt = found[1]
    scene = ckpt["scene"]
    box = SceneBox(tuple(scene["box_lo"]), tuple(scene["box_hi"]))
    model = make_model(cfg, box, scene["background"])
    model.load_state_dict(ckpt["model"])
    model.to(device or pick_device()).eval()
    return cfg, model, ckpt, meta
