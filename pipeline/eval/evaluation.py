"""The eval stage: score a trained run's novel views against held-out ground truth; write a report.

Output (``EVAL_DIR``, written atomically by :func:`run_eval`, which holds its directory lock)::

    metrics.json      per view and summary (PSNR, SSIM, LPIPS or its absence, depth abs-rel/RMSE,
                      mask IoU, render time), train time, model size, preset, machine, protocol,
                      and the figures of every earlier stage found in the run's lineage
    views/NAME.png    prediction | truth | error map (|difference| x 4, per pixel mean over RGB)
    index.html        one static page (:mod:`pipeline.eval.report`): protocol, figures, images
    geometry.png      the run's surface coloured by its distance to the truth | the truth coloured
                      by its distance to the surface (:mod:`pipeline.eval.geometry`; true meshes)
    mesh.ply          that surface, in the truth's frame
    orbit.mp4         the field along an orbit of the training cameras, and depth.mp4 its z-depth
                      (:func:`pipeline.eval.videos.write_report_videos`; none with ``videos=None``)

Recovered poses: the true test cameras are mapped into the reconstruction by the pose stage's
Sim(3), scored on the synth dataset they came from, depths in true units (:func:`truth_source`).

LPIPS needs backbone weights that no package ships and nothing may download: it is computed only
when ``--lpips PATH`` names a TorchScript LPIPS model (``model(a, b)`` on ``[1, 3, h, w]`` tensors
in ``[-1, 1]``), and reported as absent otherwise, never approximated.

A truth dataset named explicitly (``data_dir``) must be the run's own or a copy
(:func:`lineage_differences`): another is refused unless forced, then the differences are logged
and kept in metrics.json as ``data_mismatch``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import resource
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf.config import DataConfig
from nerf.data.loader import dataset_identity
from nerf.engine.rundir import RunDirError, read_config
from nerf.export.images import view_stems
from pipeline.core import imageio
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    package_versions,
    read_json_or,
    refuse_non_directory,
    write_json_atomic,
)
from pipeline.core.machine import machine_info
from pipeline.core.sim3 import Sim3
from pipeline.eval.geometry import GeometryConfig, NotScored, score_geometry, summary_fields
from pipeline.eval.report import report_html
from pipeline.eval.score import PROTOCOL, evaluate_run
from pipeline.eval.videos import REPORT_VIDEO, VideoSettings, write_report_videos

EVAL_FORMAT = 1
METRICS_FILE = "metrics.json"  # an eval directory is complete once it holds this
SYNTH_SETTINGS = ("res", "views", "seed", "spp", "layout")  # named when two synth datasets differ

log = logging.getLogger(__name__)


class EvalError(NerflabError, ValueError):
    pass


class LineageError(EvalError):
    """The truth dataset is not the one the run was trained on (another scene, resolution or camera
    set)."""


def lineage(run_dir: Path) -> dict:
    """Figures of the stages that produced a run: train meta, pose report, synth meta."""
    out: dict = {}
    meta = read_json_or(run_dir / "meta.json") or {}
    out["train"] = {
        k: meta.get(k)
        for k in (
            "preset",
            "steps",
            "train_seconds",
            "n_params",
            "precision",
            "device",
            "image_size",
            "n_train_images",
            "val_psnr_linear",
            "decisions",
        )
    }
    data_dir = Path(meta.get("data_dir", ""))
    dmeta = read_json_or(data_dir / "meta.json") or {}
    if dmeta.get("stage") == "pose":
        rep = read_json_or(data_dir / "pose_report.json") or {}
        out["pose"] = {
            "data_dir": str(data_dir),
            "config": rep.get("config"),
            "timings": rep.get("timings"),
            "n_registered": rep.get("n_registered"),
            "n_views": rep.get("n_views"),
            "n_points3D": rep.get("n_points3D"),
            "mean_reprojection_error_px": rep.get("mean_reprojection_error_px"),
            "truth": (rep.get("truth") or {}).get("summary"),
        }
        # the synth dataset the poses were recovered from, or the truth kept apart from a bare
        # folder
        synth_dir = Path(dmeta.get("truth") or dmeta.get("input", ""))
        smeta = read_json_or(synth_dir / "meta.json") or {}
    else:
        synth_dir, smeta = data_dir, dmeta
    if smeta.get("stage") == "synth":
        out["synth"] = {
            "data_dir": str(synth_dir),
            "scene": smeta.get("scene", {}).get("name"),
            "config": smeta.get("config"),
            "variant": smeta.get("renderer", {}).get("variant"),
            "timings": {
                k: v for k, v in smeta.get("timings", {}).items() if not isinstance(v, list)
            },
        }
    out["_pose_dataset"] = dmeta if dmeta.get("stage") == "pose" else None
    out["_synth_dir"] = str(synth_dir) if smeta.get("stage") == "synth" else None
    return out


def _lpips_model(path: str | None):
    if not path:
        return None, "absent: no LPIPS weights supplied (a TorchScript LPIPS model)"
    import torch

    p = Path(path)
    if not p.is_file():
        raise EvalError(f"{p}: LPIPS model not found")
    try:
        return torch.jit.load(str(p), map_location="cpu").eval(), f"computed with {p}"
    except Exception as e:
        raise EvalError(f"{p}: cannot load as a TorchScript LPIPS model: {e}") from e


def _lpips(model, a: np.ndarray, b: np.ndarray) -> float:
    import torch

    ta = torch.from_numpy(a.astype(np.float32)).permute(2, 0, 1)[None] * 2 - 1
    tb = torch.from_numpy(b.astype(np.float32)).permute(2, 0, 1)[None] * 2 - 1
    with torch.no_grad():
        return float(model(ta, tb).reshape(-1)[0])


def side_by_side(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``[h, 3w, 3]``: prediction | truth | error map (mean |difference| x 4, inferno-like ramp)."""
    err = np.clip(np.abs(pred - truth).mean(-1) * 4.0, 0.0, 1.0)
    ramp = np.stack(
        [
            np.clip(1.5 * err, 0, 1),
            np.clip(1.5 * err - 0.5, 0, 1),
            np.clip(3 * err - 2, 0, 1) * 0.8 + 0.2 * err,
        ],
        -1,
    )
    return np.concatenate([pred, truth, ramp], 1)


def run_meta(run_dir: Path) -> dict:
    """The meta.json of a complete training run; refuses anything else."""
    meta = read_json_or(run_dir / "meta.json")
    if meta is None or not (run_dir / "config.json").is_file():
        raise EvalError(f"{run_dir}: not a nerflab run directory (no meta.json/config.json)")
    if not meta.get("complete"):
        ckpts = run_dir / "checkpoints"
        has_ckpt = ckpts.is_dir() and any(ckpts.glob("*.pt"))
        raise EvalError(
            f"{run_dir}: the training run is incomplete (killed or still running); "
            + (
                "resume it before evaluating"
                if has_ckpt
                else "it stopped before its first checkpoint, so there is nothing to resume: "
                "train it again into this directory"
            )
        )
    return meta


@dataclass(frozen=True)
class TruthSource:
    """Where the held-out truth comes from and how its cameras map into the model's frame."""

    data_dir: Path | None  # ground-truth dataset (None: the dataset the run was trained on)
    pose_map: Sim3 | None  # truth frame -> reconstruction frame (a run trained on recovered poses)


def truth_source(stages: dict, data_dir: str | Path | None) -> TruthSource:
    """Pop the lineage's private entries from ``stages`` and decide where the truth comes from.

    Trained on recovered poses: render the *true* test cameras mapped into the reconstruction, with
    the truth from the synth dataset the poses were recovered from (unless ``data_dir`` names one).
    """
    pose_ds = stages.pop("_pose_dataset")
    synth_dir = stages.pop("_synth_dir")
    truth_dir = Path(data_dir) if data_dir else None
    if pose_ds is not None and pose_ds.get("sim3_recon_from_true"):
        truth = truth_dir or (Path(synth_dir) if synth_dir else None)
        recon = Path((stages.get("pose") or {}).get("data_dir") or "")
        # the true cameras are mapped into the reconstruction; the reconstruction's own cameras
        # are not (without a truth dataset, or told to score on the pose dataset, its recovered
        # test views are scored)
        if truth is not None and truth.resolve() != recon.resolve():
            return TruthSource(truth, Sim3.from_dict(pose_ds["sim3_recon_from_true"]))
    return TruthSource(truth_dir, None)


def _synth_fingerprint(meta: dict | None) -> str | None:
    return meta.get("fingerprint") if meta and meta.get("stage") == "synth" else None


def _synth_differences(ref: dict, other: dict) -> list[str]:
    """The scene and render settings in which two synth meta.json differ, as
    ``"what X (the run's: Y)"``."""
    out = []
    ref_name, other_name = ((m.get("scene") or {}).get("name") for m in (ref, other))
    if ref_name != other_name:
        out.append(f"scene {other_name!r} (the run's: {ref_name!r})")
    rc, oc = ref.get("config") or {}, other.get("config") or {}
    out += [
        f"synth {k} {oc.get(k)} (the run's: {rc.get(k)})"
        for k in SYNTH_SETTINGS
        if rc.get(k) != oc.get(k)
    ]
    return out


def reference_synth_meta(meta: dict) -> tuple[str | None, dict]:
    """The synth fingerprint of the scene a run was trained on and that dataset's meta.json ({} if
    gone).

    Trained on a synth dataset: its meta.json. Trained on poses the pose stage recovered: the
    fingerprint the pose stage recorded of its input (``input_fingerprint``), and the input's
    meta.json.
    """
    dmeta = read_json_or(Path(meta.get("data_dir", "")) / "meta.json") or {}
    if dmeta.get("stage") == "pose":
        smeta = read_json_or(Path(dmeta.get("input", "")) / "meta.json") or {}
        return dmeta.get("input_fingerprint") or _synth_fingerprint(smeta), smeta
    return _synth_fingerprint(dmeta), dmeta


def lineage_differences(meta: dict, data_cfg: DataConfig, data_dir: str | Path) -> list[str]:
    """What tells ``data_dir`` apart from the dataset the run of ``meta`` (its meta.json) was
    trained on; ``[]`` when it is that dataset or a copy of it.

    The rule, strongest evidence first (eval scores the *test* views, which the training fingerprint
    does not cover, so what is compared is the identity of the dataset the views belong to):

    1. Both are synth datasets of known fingerprint (the run's through its data directory's
       meta.json, or, trained on recovered poses, the fingerprint the pose stage recorded of its
       input): the synth fingerprint covers the scene, the cameras, the resolution and the render
       settings. Equal: the same dataset, whatever was edited around it (split lists). Different:
       another scene or render, named by the scene and the settings (:data:`SYNTH_SETTINGS`) that
       differ.
    2. Otherwise the run's ``data_fingerprint`` (JSON and training/validation image bytes, see
       :func:`nerf.data.loader.dataset_identity`) recomputed for ``data_dir`` with the run's data
       config: equal, the same dataset; different, named by image size (at the run's downscale),
       number of training cameras or their names, else "other training images or cameras".
    """
    other_dir = Path(data_dir)
    ref_fp, ref_meta = reference_synth_meta(meta)
    other_meta = read_json_or(other_dir / "meta.json") or {}
    other_fp = _synth_fingerprint(other_meta)
    if ref_fp and other_fp:
        if ref_fp == other_fp:
            return []
        fallback = f"another synth render (fingerprint {other_fp}, the run's: {ref_fp})"
        return _synth_differences(ref_meta, other_meta) or [fallback]
    ident = dataset_identity(other_dir, data_cfg)
    if ident.fingerprint == meta.get("data_fingerprint"):
        return []
    diffs = []
    size = list(ident.image_size)
    if meta.get("image_size") and size != list(meta["image_size"]):
        diffs.append("image size {}x{} (the run's: {}x{})".format(*size, *meta["image_size"]))
    n_run = meta.get("n_train_images")
    if n_run is not None and len(ident.train_names) != n_run:
        diffs.append(f"{len(ident.train_names)} training cameras (the run's: {n_run})")
    elif Path(meta.get("data_dir", "")).is_dir():
        with contextlib.suppress(NerflabError):
            ref_names = dataset_identity(meta["data_dir"], data_cfg).train_names
            other = [n for n in ident.train_names if n not in set(ref_names)]
            if other:
                diffs.append(
                    f"training cameras named {other[:3]}{' ...' if len(other) > 3 else ''} "
                    "that the run's dataset does not have"
                )
    fallback = (
        f"other training images or cameras (fingerprint {ident.fingerprint}, the run's: "
        f"{meta.get('data_fingerprint')})"
    )
    return diffs or [fallback]


def check_lineage(
    run_dir: Path, meta: dict, data_dir: str | Path, force: bool, allow_outside_root: bool = False
) -> list[str]:
    """:func:`lineage_differences`, refused (:class:`LineageError`) unless ``force`` (then
    logged); ``allow_outside_root``: read datasets whose frames name files outside them."""
    data_cfg = read_config(run_dir).data
    if allow_outside_root:
        data_cfg = dataclasses.replace(data_cfg, allow_outside_root=True)
    diffs = lineage_differences(meta, data_cfg, data_dir)
    if diffs and not force:
        raise LineageError(
            f"{data_dir}: not the dataset {run_dir} was trained on ({meta.get('data_dir')}): "
            f"{'; '.join(diffs)}; evaluate on that dataset (or a copy of it), or force the "
            "evaluation to score it anyway"
        )
    if diffs:
        log.warning(
            "%s: evaluated although it is not the dataset %s was trained on: %s",
            data_dir,
            run_dir,
            "; ".join(diffs),
        )
    return diffs


def score_views(
    run_dir: Path, source: TruthSource, limit: int | None, allow_outside_root: bool = False
) -> tuple[dict, float]:
    """:func:`~pipeline.eval.score.evaluate_run` with the images kept, and its duration in
    seconds."""
    t0 = time.perf_counter()
    try:
        ev = evaluate_run(
            run_dir,
            data_dir=source.data_dir,
            limit=limit,
            keep_images=True,
            pose_map=source.pose_map,
            allow_outside_root=allow_outside_root,
            dolly=True,
        )
    except RunDirError as e:
        raise EvalError(str(e)) from e
    return ev, time.perf_counter() - t0


def write_views(views_dir: Path, ev: dict, lpips_model) -> None:
    """``views/NAME.png`` per view (``side_by_side``; NAME unique and inside ``views_dir``:
    :func:`~nerf.export.images.view_stems`); adds ``lpips`` (with a model) and ``image`` to each
    row."""
    views_dir.mkdir()
    stems = view_stems([row["name"] for row in ev["views"]], (".png",))
    for row, im, stem in zip(ev["views"], ev["images"], stems):
        if lpips_model is not None:
            row["lpips"] = _lpips(lpips_model, im["pred"], im["truth"])
        imageio.write_png(views_dir / f"{stem}.png", side_by_side(im["pred"], im["truth"]))
        row["image"] = f"{views_dir.name}/{stem}.png"


def checkpoint_mb(run_dir: Path) -> float | None:
    final = run_dir / "checkpoints" / "final.pt"
    return final.stat().st_size / 2**20 if final.exists() else None


def unscored(
    summary: dict, stages: dict, lpips_note: str, geometry: dict | None = None
) -> list[dict]:
    """What the eval could not score and why (``{"what", "why"}``): a user's capture has no truth
    for its depth or its cameras, and that must be said, not left as empty cells."""
    out = []
    if summary.get("depth_abs_rel") is None:
        out.append(
            {
                "what": "depth error",
                "why": "the test views come without true depth maps (no synth truth)",
            }
        )
    if summary.get("mask_iou") is None:
        out.append({"what": "mask IoU", "why": "the test views come without masks or alpha"})
    pose = stages.get("pose")
    if pose is not None and not pose.get("truth"):
        out.append(
            {
                "what": "pose error",
                "why": "no true cameras (the pose stage's truth-free confidence "
                "check stands in: pose_report.json 'confidence')",
            }
        )
    if summary.get("lpips") is None:
        out.append({"what": "LPIPS", "why": lpips_note})
    if geometry is not None and geometry.get("not_scored"):
        out.append({"what": "geometry", "why": geometry["not_scored"]})
    elif geometry is not None and pose is not None and geometry.get("sparse_points") is None:
        out.append(
            {
                "what": "sparse-point accuracy",
                "why": "the pose dataset keeps no sparse points or no Sim(3) to the truth",
            }
        )
    return out


def geometry_record(
    run_dir: Path,
    meta: dict,
    stages: dict,
    out_dir: Path,
    cfg: GeometryConfig,
    truth_dir: str | Path | None,
) -> dict:
    """:func:`pipeline.eval.geometry.score_geometry`, or ``{"not_scored": why}`` (no true meshes, no
    surface)."""
    try:
        return score_geometry(
            run_dir, meta, stages, out_dir, cfg, Path(truth_dir) if truth_dir else None
        )
    except NotScored as e:
        log.info("geometry not scored: %s", e)
        return {"not_scored": str(e)}


def metrics_record(
    run_dir: Path,
    meta: dict,
    ev: dict,
    source: TruthSource,
    stages: dict,
    lpips_note: str,
    has_lpips: bool,
    eval_s: float,
    geometry: dict | None = None,
) -> dict:
    """metrics.json (see the module docstring); adds the mean ``lpips`` (or None) and the geometry's
    headline figures (:func:`pipeline.eval.geometry.summary_fields`, None where not scored) to the
    summary."""
    s = ev["summary"]
    s["lpips"] = float(np.mean([r["lpips"] for r in ev["views"]])) if has_lpips else None
    s.update(summary_fields(geometry))
    cameras = (
        "true test cameras mapped into the reconstruction frame by the pose stage's Sim(3)"
        if source.pose_map is not None
        else "the dataset's test cameras"
    )
    return {
        "stage": "eval",
        "eval_format": EVAL_FORMAT,
        "run_dir": str(run_dir.resolve()),
        "truth_dir": str(source.data_dir.resolve()) if source.data_dir else meta.get("data_dir"),
        "preset": ev["config"].preset,
        "summary": s,
        "views": ev["views"],
        "protocol": {
            **PROTOCOL,
            "image_size": s["image_size"],
            "frames": ev["frames"],
            "split": ev["split"],
            "lpips": lpips_note,
            "cameras": cameras,
        },
        "train_seconds": meta.get("train_seconds"),
        "steps": meta.get("steps"),
        "model_size": {"n_params": meta.get("n_params"), "checkpoint_mb": checkpoint_mb(run_dir)},
        "peak_memory_mb": _peak_rss_mb(),
        "eval_seconds": eval_s,
        "machine": machine_info(),
        "versions": package_versions(),
        "stages": stages,
        "geometry": geometry,
        "not_scored": unscored(s, stages, lpips_note, geometry),
    }


def copy_plot(tradeoff_png: str | Path | None, out_dir: Path) -> bool:
    """Copy a trade-off plot to ``out_dir/tradeoff.png`` when one is given and exists."""
    if tradeoff_png and Path(tradeoff_png).is_file():
        shutil.copy(tradeoff_png, out_dir / "tradeoff.png")
    return (out_dir / "tradeoff.png").exists()


def run_eval(
    run_dir: str | Path,
    out_dir: str | Path,
    data_dir: str | Path | None = None,
    lpips: str | None = None,
    limit: int | None = None,
    tradeoff_png: str | Path | None = None,
    force: bool = False,
    geometry: GeometryConfig | None = None,
    videos: VideoSettings | None = REPORT_VIDEO,
    allow_outside_root: bool = False,
) -> dict:
    """Evaluate ``run_dir`` on its test views and write ``out_dir`` atomically (see module
    docstring), holding its :func:`~pipeline.core.fsutil.directory_lock` (a second eval into it is
    refused at once).

    ``allow_outside_root``: read a dataset whose frames name files outside it (refused otherwise,
    unless the run was trained so: :mod:`nerf.data.frame_paths`).

    ``force``: evaluate on a ``data_dir`` that is not the run's dataset (see
    :func:`lineage_differences`).
    ``geometry``: how the surface is scored against the true meshes (None:
    :class:`~pipeline.eval.geometry.GeometryConfig`'s defaults; ``resolution = 0``: not at all).
    ``videos``: the report's orbit and depth videos (None: none).
    """
    run_dir, out_dir = Path(run_dir), refuse_non_directory(out_dir)
    if limit is not None and limit < 1:
        raise EvalError(f"limit must be 1 or more test views, got {limit}")
    with directory_lock(out_dir, "eval report"):
        return _eval_locked(
            run_dir,
            out_dir,
            data_dir,
            lpips,
            limit,
            tradeoff_png,
            force,
            geometry,
            videos,
            allow_outside_root,
        )


def _eval_locked(
    run_dir: Path,
    out_dir: Path,
    data_dir: str | Path | None,
    lpips: str | None,
    limit: int | None,
    tradeoff_png: str | Path | None,
    force: bool,
    geometry: GeometryConfig | None = None,
    videos: VideoSettings | None = REPORT_VIDEO,
    allow_outside_root: bool = False,
) -> dict:
    """:func:`run_eval` once the lock of ``out_dir`` is held."""
    meta = run_meta(run_dir)
    mismatch = (
        check_lineage(run_dir, meta, data_dir, force, allow_outside_root)
        if data_dir is not None
        else []
    )
    lpips_model, lpips_note = _lpips_model(lpips)
    stages = lineage(run_dir)
    source = truth_source(stages, data_dir)
    ev, eval_s = score_views(run_dir, source, limit, allow_outside_root)
    with atomic_directory(out_dir) as tmp:
        write_views(tmp / "views", ev, lpips_model)
        geo = geometry_record(run_dir, meta, stages, tmp, geometry or GeometryConfig(), data_dir)
        metrics = metrics_record(
            run_dir, meta, ev, source, stages, lpips_note, lpips_model is not None, eval_s, geo
        )
        if mismatch:
            metrics["data_mismatch"] = mismatch
        metrics["videos"] = (
            write_report_videos(run_dir, tmp, videos) if videos else {"skipped": "not asked for"}
        )
        write_json_atomic(tmp / METRICS_FILE, metrics)
        has_plot = copy_plot(tradeoff_png, tmp)
        (tmp / "index.html").write_text(report_html(metrics, has_plot))
    return metrics


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
