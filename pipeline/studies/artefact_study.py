"""What each capture artefact costs and each handling feature buys (``nerflab capture-study``).

The built-in ``capture`` scene (an object on a textured ground under a visible textured sky) is
rendered clean, with each artefact alone and with all of them; each dataset goes the way of a
user's capture (pose scored against the truth apart, train with the fast preset for fixed minutes,
eval on the held-out every-8th images; features decided from the data). Where a feature handles an
artefact, the same data runs again with it off: the table shows what it buys.

=============  =====================================  =======================================
case           artefact                               feature switched off beside it
=============  =====================================  =======================================
clean          none (ground and sky are real)         contraction, distortion loss (below)
distortion     lens k1 k2 p1 p2                       distortion model (``--camera-model pinhole``)
drift          exposure and white-balance drift       per-image appearance (``--appearance off``)
noise          shot + read noise                      --
jpeg           JPEG quality 90                        --
motion_blur    camera moving during the shutter       --
defocus        thin lens                              --
all            every artefact above                   each of the four
no_drift       every artefact but the drift           --
=============  =====================================  =======================================

(contraction: ``--contraction off``; distortion loss: ``--distortion-loss off``.) Entry point
:func:`run_study` (the columns: :func:`row`); each step is skipped when its output exists, so an
interrupted study resumes; ``OUT`` (one writer: its lock) gets ``results.json`` and ``table.md``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    directory_lock,
    refuse_non_directory,
    write_json_atomic,
    write_text_atomic,
)
from pipeline.orchestrate.runner import synth_command
from synth.artefacts import CaptureSpec
from synth.layouts import TRUTH_DIR
from synth.scene import get_scene


@dataclass(frozen=True)
class Case:
    name: str
    capture: CaptureSpec  # the artefacts rendered
    jpeg: int | None  # JPEG quality of the bare folder (None: PNG)
    ablations: tuple[tuple[str, str, list[str]], ...] = ()  # (variant name, stage, extra arguments)


CONTRACTION_OFF = ("no-contraction", "train", ["--contraction", "off"])
PINHOLE = ("pinhole-model", "pose", ["--camera-model", "pinhole"])
APPEARANCE_OFF = ("no-appearance", "train", ["--appearance", "off"])
DISTORTION_LOSS_OFF = ("no-distortion-loss", "train", ["--distortion-loss", "off"])


def cases() -> list[Case]:
    """The study's datasets: clean, each artefact of the capture scene alone, all together."""
    full = get_scene("capture").capture
    clean = CaptureSpec()
    alone = {
        "distortion": dataclasses.replace(clean, distortion=full.distortion),
        "drift": dataclasses.replace(
            clean, exposure_stops=full.exposure_stops, white_balance=full.white_balance
        ),
        "noise": dataclasses.replace(clean, noise_shot=full.noise_shot, noise_read=full.noise_read),
        "jpeg": clean,
        "motion_blur": dataclasses.replace(clean, motion_blur_px=full.motion_blur_px),
        "defocus": dataclasses.replace(clean, aperture_radius=full.aperture_radius),
    }
    jpeg = get_scene("capture").jpeg_quality
    out = [Case("clean", clean, None, (CONTRACTION_OFF, DISTORTION_LOSS_OFF))]
    for name, spec in alone.items():
        abl = {"distortion": (PINHOLE,), "drift": (APPEARANCE_OFF,)}.get(name, ())
        out.append(Case(name, spec, jpeg if name == "jpeg" else None, abl))
    out.append(
        Case("all", full, jpeg, (PINHOLE, APPEARANCE_OFF, CONTRACTION_OFF, DISTORTION_LOSS_OFF))
    )
    # the capture as a phone with locked exposure and white balance gives it: raw PSNR needs no
    # appearance fit (docs/decisions.md#pipeline-capture-study-cases)
    out.append(
        Case("no_drift", dataclasses.replace(full, exposure_stops=0.0, white_balance=0.0), jpeg)
    )
    return out


def variant_names() -> list[str]:
    """``auto`` and every feature-off variant of the study's cases."""
    return ["auto", *dict.fromkeys(n for c in cases() for n, _, _ in c.ablations)]


def synth_args(case: Case, out: Path, res: int, views: int, spp: int) -> list[str]:
    c = case.capture
    args = synth_command("capture", out, res, views, spp) + [
        "--layout",
        "capture",
        "--clean",
        "--exposure-drift",
        str(c.exposure_stops),
        "--wb-drift",
        str(c.white_balance),
        "--noise-shot",
        str(c.noise_shot),
        "--noise-read",
        str(c.noise_read),
        "--distortion=" + ",".join(str(v) for v in c.distortion),
        "--motion-blur",
        str(c.motion_blur_px),
        "--aperture",
        str(c.aperture_radius),
    ]
    if case.jpeg is not None:
        args += ["--jpeg", str(case.jpeg)]
    return args


def run_steps(steps: list[tuple[str, Path, list[str]]], log) -> dict[str, float]:
    """Run ``(name, marker, nerflab arguments)`` steps not yet done; seconds of each step run."""
    seconds = {}
    for name, marker, args in steps:
        if marker.exists():
            continue
        log(f"  [{name}] nerflab {' '.join(args)}")
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, "-m", "pipeline.commands", *args])
        seconds[name] = time.perf_counter() - t0
        if rc != 0:
            raise StudyStepError(f"step {name!r} failed (exit {rc}): nerflab {' '.join(args)}")
    return seconds


class StudyStepError(NerflabError, RuntimeError):
    """A pipeline step of the study failed; its own message was printed above."""


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _get(d: dict, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def row(case: str, variant: str, run_dir: Path) -> dict:
    """One table row from the pose report, the eval metrics and the run's meta.json.

    Columns: registered views, mean rotation error (deg), focal error (%), k1 error (%), held-out
    PSNR raw and with the appearance protocols, depth error on the object against the truth (abs
    rel), whether the run learned per-image appearance and view-dependent colour, its steps and
    training seconds (pose seconds are in results.json).
    """
    pose = _read(run_dir / "pose" / "pose_report.json")
    truth = pose.get("truth") or {}
    summ = truth.get("summary") or {}
    intr = truth.get("intrinsics") or {}
    metrics = _read(run_dir / "eval" / "metrics.json")
    s = metrics.get("summary") or {}
    train_meta = _read(run_dir / "nerf" / "meta.json")
    return {
        "case": case,
        "variant": variant,
        "registered": pose.get("n_delivered", pose.get("n_registered")),
        "views": pose.get("n_views"),
        "correct": summ.get("n_correct"),
        "rot_err_deg": _get(summ, "rotation_error_deg", "mean"),
        "focal_err_pct": intr.get("focal_error_pct"),
        "k1_err_pct": intr.get("k1_error_pct"),
        "camera_model": _get(pose, "camera_model", "chosen"),
        "psnr": s.get("psnr"),
        "psnr_lr": s.get("psnr_lr"),
        "psnr_affine": s.get("psnr_affine"),
        "depth_abs_rel": s.get("depth_abs_rel"),
        # what the run decided (auto) or was told
        "appearance": decision_value(train_meta, "appearance"),
        # the probe's answer (the capture has no meta)
        "view_dependence": decision_value(train_meta, "view_dependence"),
        "steps": train_meta.get("steps"),
        "train_s": train_meta.get("train_seconds") or metrics.get("train_seconds"),
    }


def decision_value(meta: dict, name: str):
    return next(
        (
            d.get("value")
            for d in meta.get("decisions") or []
            if isinstance(d, dict) and d.get("name") == name
        ),
        None,
    )


def plan_case(
    case: Case,
    variant: str,
    extra: tuple[str, list[str]] | None,
    root: Path,
    data: Path,
    minutes: float,
    preset: str,
) -> list[tuple[str, Path, list[str]]]:
    d = root / f"{case.name}-{variant}"
    pose = [
        "pose",
        str(data / "images"),
        "--out",
        str(d / "pose"),
        "--intrinsics",
        "estimate",
        "--truth",
        str(data / TRUTH_DIR),
    ]
    train = [
        "train",
        str(d / "pose"),
        "--out",
        str(d / "nerf"),
        "--preset",
        preset,
        "--minutes",
        str(minutes),
        "-q",
    ]
    if extra is not None:
        (pose if extra[0] == "pose" else train).extend(extra[1])
    if (d / "nerf" / "checkpoints").is_dir() and not (
        d / "nerf" / "checkpoints" / "final.pt"
    ).exists():
        train.append("--resume")
    return [
        ("pose", d / "pose" / "meta.json", pose),
        ("train", d / "nerf" / "checkpoints" / "final.pt", train),
        ("eval", d / "eval" / "metrics.json", ["eval", str(d / "nerf"), "--out", str(d / "eval")]),
    ]


def run_study(
    out: str | Path,
    res: int = 256,
    views: int = 48,
    spp: int = 64,
    minutes: float = 5.0,
    preset: str = "fast",
    only: list[str] | None = None,
    log=print,
    variants_only: list[str] | None = None,
) -> list[dict]:
    """Run the study's cases (``only`` of them, ``variants_only`` of their runs) into ``out``; the
    rows of ``results.json`` and ``table.md``: this call's, after the rows an earlier call with the
    same settings wrote for runs this one left out (a partial rerun adds to the table, it does not
    shrink it)."""
    out = refuse_non_directory(Path(out))
    out.mkdir(parents=True, exist_ok=True)
    settings = {"res": res, "views": views, "spp": spp, "minutes": minutes, "preset": preset}
    with directory_lock(out, "capture study"):
        earlier = _read(out / "results.json")
        kept = earlier.get("rows", []) if {k: earlier.get(k) for k in settings} == settings else []
        rows = []
        for case in cases():
            if only and case.name not in only:
                continue
            data = out / f"data-{case.name}"
            log(f"[{case.name}]")
            synth_s = run_steps(
                [
                    (
                        "synth",
                        data / TRUTH_DIR / "meta.json",
                        synth_args(case, data, res, views, spp),
                    )
                ],
                log,
            )
            variants = [("auto", None), *((n, (stage, args)) for n, stage, args in case.ablations)]
            variants = [v for v in variants if not variants_only or v[0] in variants_only]
            for variant, extra in variants:
                # a step that fails (pose refusing a capture it cannot trust) is a result, not the
                # end
                try:
                    secs, error = (
                        run_steps(plan_case(case, variant, extra, out, data, minutes, preset), log),
                        None,
                    )
                except StudyStepError as e:
                    secs, error = {}, str(e)
                    log(f"  {case.name}-{variant}: {e}")
                r = row(case.name, variant, out / f"{case.name}-{variant}")
                r.update(synth_s=synth_s.get("synth"), pose_s=secs.get("pose"), error=error)
                rows.append(r)
                write_json_atomic(out / "results.json", {**settings, "rows": _merged(kept, rows)})
        rows = _merged(kept, rows)
        write_text_atomic(out / "table.md", table(rows))
    return rows


def _merged(earlier: list[dict], new: list[dict]) -> list[dict]:
    """``new`` over ``earlier`` by (case, variant), in the order of :func:`cases` and their
    variants."""
    by = {(r.get("case"), r.get("variant")): r for r in [*earlier, *new]}
    order = [(c.name, v) for c in cases() for v in ("auto", *(n for n, _, _ in c.ablations))]
    return sorted(
        by.values(),
        key=lambda r: (
            order.index((r.get("case"), r.get("variant")))
            if (r.get("case"), r.get("variant")) in order
            else len(order)
        ),
    )


COLUMNS = (
    "case",
    "variant",
    "registered",
    "correct",
    "rot_err_deg",
    "focal_err_pct",
    "k1_err_pct",
    "camera_model",
    "psnr",
    "psnr_lr",
    "psnr_affine",
    "depth_abs_rel",
    "appearance",
    "view_dependence",
    "steps",
    "train_s",
)


def table_cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1 else f"{v:.2f}"
    return str(v)


def table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(table_cell(r.get(k)) for k in COLUMNS) + " |" for r in rows]
    failed = [f"- {r['case']}-{r['variant']}: {r['error']}" for r in rows if r.get("error")]
    return "\n".join(lines + (["", "Failed steps:", *failed] if failed else [])) + "\n"
