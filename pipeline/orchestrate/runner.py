"""``nerflab run``: synth -> pose -> train -> eval from Python, the same steps as ``make pipeline``.

A step is skipped when its output is complete (``data/meta.json``, ``pose/meta.json``, a run whose
``meta.json`` says complete with its final.pt, ``eval-PRESET-POSES/metrics.json``) and its
``step.json`` holds the fingerprint of today's inputs and arguments
(:mod:`pipeline.orchestrate.step_record`); an output made from other inputs is refused, naming what
changed, or with ``force`` redone, with every step after it. A failed step stops the chain with its
message; running again resumes (an interrupted training run, or resume, from its last checkpoint).
``summarize`` gathers many runs into one table (``make batch``).

A user's capture: ``--images DIR`` (a folder of PNG/JPG photos) runs pose -> train -> eval on it,
``--video FILE`` first extracts the sharpest frame of each of ``--frames`` windows into
``OUT/frames`` (``nerflab frames``). Without truth the pose stage estimates the camera (model
chosen from the data) and checks its poses without truth; the held-out views are every 8th image
(the mip-NeRF 360 protocol) and are scored as recorded. ``--truth DIR`` names a dataset with the
true cameras (synth's ``truth/``), for scoring the poses too; the capture layout's own ``truth/``
next to ``images/`` is found without it.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

from nerf.engine.rundir import META, final_checkpoint, has_checkpoint_files
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import directory_lock, read_json_or, write_json_atomic, write_text_atomic
from pipeline.eval.evaluation import METRICS_FILE
from pipeline.orchestrate.step_record import (
    differences,
    read_record,
    step_record,
    upstream_of,
    write_record,
)
from synth.dataset import RenderConfig
from synth.layouts import TRUTH_DIR
from synth.scene import get_scene


class Step(NamedTuple):
    """One step of a pipeline run: a nerflab subcommand and how to tell it is done."""

    name: str  # the subcommand (synth, frames, pose, train, eval)
    marker: Path  # complete once it exists (a JSON one: unless it says "complete": false)
    args: list[str]  # the nerflab command line, the subcommand first
    out: Path  # the directory the step writes (its --out)
    inputs: tuple[Path, ...] = ()  # the user's inputs it reads (their content is fingerprinted)
    hands_on: tuple[Path, ...] = ()  # files it must hold, whose stamps the next step's fingerprint
    # holds (a run's final.pt: a resume replaces it)


class StaleStepError(NerflabError):
    """A step's output was made from other inputs or arguments than the run asks for."""


KEPT_WITHOUT_FORCE = ("train",)  # steps whose output is never discarded unless forced


def scene_layout(scene: str) -> str:
    """The layout a scene is written in by default ("" when it names none, or cannot be read
    here)."""
    try:
        return get_scene(scene).layout
    except NerflabError:
        return ""  # synth reports the problem when it runs


def scene_views(scene: str) -> int:
    """How many views a scene is rendered with by default (its own count, else synth's default)."""
    try:
        return get_scene(scene).camera.views or RenderConfig.views
    except NerflabError:
        return RenderConfig.views  # synth reports the problem when it runs


def step_dirs(out: Path, preset: str, poses: str) -> dict[str, Path]:
    data = out / "data"
    train_data = out / "pose" if poses == "colmap" else data
    tag = f"{preset}-{poses}"
    return {
        "data": data,
        "pose": out / "pose",
        "train_data": train_data,
        "run": out / f"nerf-{tag}",
        "eval": out / f"eval-{tag}",
    }


def synth_command(
    scene: str, out: Path, res: int, views: int, spp: int, seed: int = 0
) -> list[str]:
    """``nerflab synth`` of ``scene`` into ``out`` at ``res`` pixels, ``views`` views, ``spp``
    samples per pixel and base ``seed`` (left out when it is synth's default, 0), quietly."""
    return ["synth", "--scene", scene, "--out", str(out)] + [
        *("--res", str(res), "--views", str(views), "--spp", str(spp)),
        *(("--seed", str(seed)) if seed else ()),
        "-q",
    ]


def user_inputs(out: Path, *paths: Path | None) -> tuple[Path, ...]:
    """The ``paths`` a run reads that are not its own outputs (those below ``out`` are fingerprinted
    through the step that made them)."""
    root = Path(out).resolve()
    return tuple(
        Path(p) for p in paths if p is not None and not Path(p).resolve().is_relative_to(root)
    )


def plan(
    scene: str,
    preset: str,
    poses: str,
    out: Path,
    res: int,
    views: int,
    spp: int,
    seed: int = 0,
    train_extra: tuple[str, ...] = (),
    eval_extra: tuple[str, ...] = (),
) -> list[Step]:
    """The steps of a run of ``scene``, in order (``train_extra`` / ``eval_extra``: words added to
    the train and eval command lines)."""
    d = step_dirs(out, preset, poses)
    synth = synth_command(scene, d["data"], res, views, spp, seed)
    scene_file = user_inputs(out, Path(scene) if Path(scene).is_file() else None)
    # a capture: images/*.jpg as a phone gives them, the truth apart in truth/
    if scene_layout(scene) == "capture":
        if poses != "colmap":
            raise ValueError(
                f"scene {scene!r} is a capture: its cameras are recovered (POSES colmap), not given"
            )
        return [
            Step("synth", d["data"] / TRUTH_DIR / "meta.json", synth, d["data"], scene_file),
            *capture_plan(
                d["data"] / "images",
                "images",
                preset,
                out,
                0,
                d["data"] / TRUTH_DIR,
                train_extra,
                eval_extra,
            ),
        ]
    steps = [Step("synth", d["data"] / "meta.json", synth, d["data"], scene_file)]
    if poses == "colmap":
        steps.append(
            Step(
                "pose",
                d["pose"] / "meta.json",
                ["pose", str(d["data"]), "--out", str(d["pose"])],
                d["pose"],
            )
        )
    return steps + train_and_eval(d, d["train_data"], preset, train_extra, eval_extra)


def capture_plan(
    source: Path,
    kind: str,
    preset: str,
    out: Path,
    frames: int,
    truth: Path | None,
    train_extra: tuple[str, ...] = (),
    eval_extra: tuple[str, ...] = (),
) -> list[Step]:
    """The steps for a user's capture: ``kind`` "images" (a folder) or "video" (a file)."""
    d = step_dirs(out, preset, "colmap")
    steps = []
    images = source
    if kind == "video":
        images = out / "frames"
        steps.append(
            Step(
                "frames",
                images / "frames.json",
                ["frames", str(source), "--out", str(images), "--frames", str(frames), "-q"],
                images,
                user_inputs(out, source),
            )
        )
    pose = ["pose", str(images), "--out", str(d["pose"]), "--intrinsics", "estimate"]
    if truth is not None:
        pose += ["--truth", str(truth)]
    read = user_inputs(out, source if kind == "images" else None, truth)
    steps.append(Step("pose", d["pose"] / "meta.json", pose, d["pose"], read))
    return steps + train_and_eval(d, d["pose"], preset, train_extra, eval_extra)


def train_and_eval(
    d: dict[str, Path],
    train_data: Path,
    preset: str,
    train_extra: tuple[str, ...] = (),
    eval_extra: tuple[str, ...] = (),
) -> list[Step]:
    """The train step (complete once its meta.json says so and final.pt exists; ``--resume`` is
    added per attempt, :func:`attempt_args`) and the eval step."""
    train = ["train", str(train_data), "--out", str(d["run"]), "--preset", preset, "-q"]
    evaluate = ["eval", str(d["run"]), "--out", str(d["eval"])]
    return [
        Step(
            "train",
            d["run"] / META,
            [*train, *train_extra],
            d["run"],
            hands_on=(final_checkpoint(d["run"]),),
        ),
        Step("eval", d["eval"] / METRICS_FILE, [*evaluate, *eval_extra], d["eval"]),
    ]


# --- whether a step is done, and what made its output --------------------------------------------


def marker_complete(marker: Path) -> bool:
    """Whether a step's marker says its output is complete: the file exists and, a JSON marker,
    does not say ``"complete": false`` (a run's meta.json while it trains, or after an interrupted
    resume)."""
    if not marker.is_file():
        return False
    if marker.suffix != ".json":
        return True
    m = read_json_or(marker)
    return isinstance(m, dict) and m.get("complete", True) is True


def step_complete(step: Step) -> bool:
    """The step's marker says complete and every file it hands on exists."""
    return marker_complete(step.marker) and all(p.is_file() for p in step.hands_on)


class StepCheck(NamedTuple):
    """A step's state against what is on disk."""

    state: str  # "up to date", "to run" (not complete, nothing else there) or "stale"
    record: dict  # the record of the step as asked for now
    why: list[str]  # stale: what differs from what made its output


def check_step(step: Step, upstream: dict | None) -> StepCheck:
    """``step`` (after ``upstream``, :func:`pipeline.orchestrate.step_record.upstream_of` of the
    step before it) against its output: up to date (complete, today's fingerprint), to run
    (incomplete and made from today's inputs, or by no one) or stale (made from other inputs, or
    complete with no record of what made it)."""
    record = step_record(step.name, step.args, step.inputs, upstream)
    old = read_record(step.out)
    complete = step_complete(step)
    if old is not None and old["fingerprint"] != record["fingerprint"]:
        return StepCheck("stale", record, differences(old, record))
    if old is None and complete:
        why = "no record of what made it (an older nerflab, make or a hand wrote it)"
        return StepCheck("stale", record, [why])
    return StepCheck("up to date" if complete else "to run", record, [])


def upstream_for(prev: Step | None) -> dict | None:
    """What the step ``prev`` hands on to the one after it (None before the first step)."""
    return None if prev is None else upstream_of(prev.name, read_record(prev.out), prev.hands_on)


def step_up_to_date(step: Step, prev: Step | None) -> bool:
    """A batch job's ``done``: ``step`` (after ``prev``) is complete, from today's inputs."""
    return check_step(step, upstream_for(prev)).state == "up to date"


def record_step(step: Step, prev: Step | None) -> None:
    """A batch job's ``on_done``: write the record of what made ``step``'s output."""
    write_record(step.out, check_step(step, upstream_for(prev)).record)


def refuse_stale(steps: list[Step]) -> None:
    """Raise :class:`StaleStepError` for the first step of the chain that is not up to date when
    it is stale (a batch refuses before any work; steps after one that must run are checked when
    they run)."""
    prev = None
    for step in steps:
        check = check_step(step, upstream_for(prev))
        if check.state == "stale":
            raise stale_error(step, check.why)
        if check.state != "up to date":
            return
        prev = step


def stale_error(step: Step, why: list[str]) -> StaleStepError:
    return StaleStepError(
        f"{step.out}: the {step.name} step's output was not made from the inputs and arguments "
        f"asked for now: {'; '.join(why)}. It is not reused: give another output directory, or "
        "remove this one, or force the redo (of this step and every step after it)"
    )


def attempt_args(step: Step, redo: bool) -> list[str]:
    """The step's command line for this attempt: a training run resumes from its checkpoints
    unless it is redone; a synth that is redone renders even where its own fingerprint matches."""
    if step.name == "train" and not redo and has_checkpoint_files(step.out):
        return [*step.args, "--resume"]
    if step.name == "synth" and redo:
        return [*step.args, "--force"]
    return list(step.args)


def discard_for_redo(step: Step) -> None:
    """Before a training run is redone: remove its directory (training refuses to overwrite a run),
    holding its lock, so that a run still training is refused instead. Other steps replace their
    output atomically when they succeed."""
    if step.name == "train" and step.out.exists():
        with directory_lock(step.out, "training run"):
            shutil.rmtree(step.out)


def capture_truth(images: Path, truth: str | Path | None) -> Path | None:
    """``truth`` when given, else the capture layout's ``truth/`` beside ``images`` (DIR/images next
    to DIR/truth, or DIR itself holding images/ and truth/), else None."""
    if truth:
        return Path(truth)
    for cand in (images.parent / "truth", images / "truth"):
        if (cand / "transforms.json").is_file():
            return cand
    return None


def _execute(steps: list[Step], force: bool = False) -> int:
    """Run the steps not yet done, in order; print where the report is (the eval step's output).

    A step that is up to date is skipped; one to run runs (a training run resumes). A stale one
    (:func:`check_step`) is redone when ``force``, or when only the step before it changed and that
    step ran just now (an eval after its training was resumed to the end), unless it is a
    :data:`KEPT_WITHOUT_FORCE` step; otherwise it is refused before it runs.

    Raises:
        StaleStepError: a stale step, neither forced nor following a step that ran just now.
    """
    prev, ran = None, False
    for step in steps:
        check = check_step(step, upstream_for(prev))
        redo = check.state == "stale"
        if check.state == "up to date":
            print(f"[{step.name}] up to date ({step.marker})")
        else:
            follows = ran and all(w.endswith("was redone or changed") for w in check.why)
            if redo and not (force or (follows and step.name not in KEPT_WITHOUT_FORCE)):
                raise stale_error(step, check.why)
            if redo:
                print(f"[{step.name}] redone: {'; '.join(check.why)}", flush=True)
                discard_for_redo(step)
            args = attempt_args(step, redo)
            print(f"[{step.name}] nerflab {' '.join(args)}", flush=True)
            rc = subprocess.call([sys.executable, "-m", "pipeline.commands", *args])
            if rc != 0:
                print(
                    f"nerflab run: step {step.name!r} failed (exit {rc}); fix the cause and run "
                    "again to resume",
                    file=sys.stderr,
                )
                return rc
            write_record(step.out, check.record)
            ran = True
        prev = step
    print(f"report: {steps[-1].out / 'index.html'}")
    return 0


def run_capture(
    images: str | Path | None = None,
    video: str | Path | None = None,
    preset: str = "fast",
    out: str | Path | None = None,
    frames: int = 48,
    truth: str | Path | None = None,
    train_extra: tuple[str, ...] = (),
    eval_extra: tuple[str, ...] = (),
    force: bool = False,
) -> int:
    """pose -> train -> eval on a folder of images, or frames -> pose -> train -> eval on a
    video (``force``: redo stale steps, :func:`_execute`)."""
    if (images is None) == (video is None):
        print("nerflab run: give one of --images DIR or --video FILE", file=sys.stderr)
        return 2
    source = Path(images or video)
    if video is not None and not source.is_file():
        print(f"nerflab run: {source}: video not found", file=sys.stderr)
        return 2
    if images is not None and not source.is_dir():
        print(f"nerflab run: {source}: image folder not found", file=sys.stderr)
        return 2
    name = (
        source.stem
        if video is not None
        else (source.parent.name if source.name == "images" else source.name)
    )
    out = Path(out or f"runs/{name}")
    truth_dir = (
        capture_truth(source, truth) if images is not None else (Path(truth) if truth else None)
    )
    kind = "video" if video is not None else "images"
    steps = capture_plan(source, kind, preset, out, frames, truth_dir, train_extra, eval_extra)
    return _execute(steps, force)


def run_pipeline(
    scene: str = "default",
    preset: str = "fast",
    poses: str = "colmap",
    out: str | Path | None = None,
    res: int = 256,
    views: int | None = None,
    spp: int = 64,
    seed: int = 0,
    train_extra: tuple[str, ...] = (),
    eval_extra: tuple[str, ...] = (),
    force: bool = False,
) -> int:
    """synth -> (pose) -> train -> eval of ``scene`` (``force``: redo stale steps,
    :func:`_execute`)."""
    if poses not in ("colmap", "true"):
        print(f"nerflab run: POSES must be colmap or true, got {poses!r}", file=sys.stderr)
        return 2
    out = Path(out or f"runs/{scene}")
    views = views or scene_views(scene)
    try:
        steps = plan(scene, preset, poses, out, res, views, spp, seed, train_extra, eval_extra)
    except ValueError as e:
        print(f"nerflab run: {e}", file=sys.stderr)
        return 2
    return _execute(steps, force)


def _round(v: float | None, nd: int) -> float | None:
    """``round(v, nd)``; None stays None (metrics.json holds null where a metric was NaN or
    infinite)."""
    return None if v is None else round(v, nd)


def summarize(root: str | Path, out: str | Path | None = None) -> list[dict]:
    """One row per ``eval-*/metrics.json`` below ``root``: CSV, JSON and Markdown side by side."""
    root = Path(root)
    rows = []
    for m in sorted(root.glob("**/eval-*/metrics.json")):
        j = json.loads(m.read_text())
        s = j["summary"]
        st = j.get("stages", {})
        pose = (st.get("pose") or {}).get("truth") or {}
        rows.append(
            {
                "run": str(m.parent.parent.relative_to(root)),
                "scene": (st.get("synth") or {}).get("scene"),
                "preset": j.get("preset"),
                "poses": m.parent.name.split("-")[-1],
                "psnr": _round(s.get("psnr"), 3),
                "ssim": _round(s.get("ssim"), 4),
                "delta_e": _round(s.get("delta_e"), 3),
                "depth_abs_rel": _round(s.get("depth_abs_rel"), 4),
                "chamfer_l1": _round(s.get("chamfer_l1"), 5),
                "fscore_1pct": _round(s.get("fscore_1pct"), 4),
                "pose_rot_err_deg": (pose.get("rotation_error_deg") or {}).get("mean"),
                "train_s": round(j.get("train_seconds") or 0.0, 1),
                "render_s": _round(s.get("render_s_median"), 3),
            }
        )
    out = Path(out or root)
    out.mkdir(parents=True, exist_ok=True)
    if rows:
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
        write_text_atomic(out / "summary.csv", buf.getvalue())
    write_json_atomic(out / "summary.json", rows)
    keys = list(rows[0]) if rows else ["run"]
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join("" if r[k] is None else str(r[k]) for k in keys) + " |" for r in rows]
    write_text_atomic(out / "summary.md", "\n".join(md) + "\n")
    return rows
