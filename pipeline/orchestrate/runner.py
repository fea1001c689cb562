"""``nerflab run``: synth -> pose -> train -> eval from Python, the same steps as ``make pipeline``.

Each step is skipped when its output marker exists (``data/meta.json``, ``pose/meta.json``,
``nerf-PRESET-POSES/checkpoints/final.pt``, ``eval-PRESET-POSES/metrics.json``); a failed step stops
the chain with its message; running again resumes (an interrupted training run is resumed from
its last checkpoint). ``summarize`` gathers many runs into one table (``make batch``).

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
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

from nerf.engine.rundir import final_checkpoint
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import write_json_atomic, write_text_atomic
from pipeline.eval.evaluation import METRICS_FILE
from synth.dataset import RenderConfig
from synth.layouts import TRUTH_DIR
from synth.scene import get_scene


class Step(NamedTuple):
    """One step of a pipeline run: a nerflab subcommand and how to tell it is done."""

    name: str  # the subcommand (synth, frames, pose, train, eval)
    marker: Path  # exists once the step is complete
    args: list[str]  # the nerflab command line, the subcommand first
    out: Path  # the directory the step writes (its --out)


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


def synth_command(scene: str, out: Path, res: int, views: int, spp: int) -> list[str]:
    """``nerflab synth`` of ``scene`` into ``out`` at ``res`` pixels, ``views`` views, ``spp``
    samples per pixel, quietly (the arguments of a synth step)."""
    return ["synth", "--scene", scene, "--out", str(out)] + [
        *("--res", str(res), "--views", str(views), "--spp", str(spp), "-q")
    ]


def plan(
    scene: str, preset: str, poses: str, out: Path, res: int, views: int, spp: int
) -> list[Step]:
    """The steps of a run of ``scene``, in order."""
    d = step_dirs(out, preset, poses)
    synth = synth_command(scene, d["data"], res, views, spp)
    # a capture: images/*.jpg as a phone gives them, the truth apart in truth/
    if scene_layout(scene) == "capture":
        if poses != "colmap":
            raise ValueError(
                f"scene {scene!r} is a capture: its cameras are recovered (POSES colmap), not given"
            )
        return [
            Step("synth", d["data"] / TRUTH_DIR / "meta.json", synth, d["data"]),
            *capture_plan(d["data"] / "images", "images", preset, out, 0, d["data"] / TRUTH_DIR),
        ]
    steps = [Step("synth", d["data"] / "meta.json", synth, d["data"])]
    if poses == "colmap":
        steps.append(
            Step(
                "pose",
                d["pose"] / "meta.json",
                ["pose", str(d["data"]), "--out", str(d["pose"])],
                d["pose"],
            )
        )
    return steps + train_and_eval(d, d["train_data"], preset)


def capture_plan(
    source: Path, kind: str, preset: str, out: Path, frames: int, truth: Path | None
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
            )
        )
    pose = ["pose", str(images), "--out", str(d["pose"]), "--intrinsics", "estimate"]
    if truth is not None:
        pose += ["--truth", str(truth)]
    steps.append(Step("pose", d["pose"] / "meta.json", pose, d["pose"]))
    return steps + train_and_eval(d, d["pose"], preset)


def train_and_eval(d: dict[str, Path], train_data: Path, preset: str) -> list[Step]:
    """The train step (resuming a run that has checkpoints but no final one) and the eval step."""
    train = ["train", str(train_data), "--out", str(d["run"]), "--preset", preset, "-q"]
    final = final_checkpoint(d["run"])
    if final.parent.is_dir() and not final.exists():
        train.append("--resume")
    return [
        Step("train", final, train, d["run"]),
        Step(
            "eval",
            d["eval"] / METRICS_FILE,
            ["eval", str(d["run"]), "--out", str(d["eval"])],
            d["eval"],
        ),
    ]


def capture_truth(images: Path, truth: str | Path | None) -> Path | None:
    """``truth`` when given, else the capture layout's ``truth/`` beside ``images`` (DIR/images next
    to DIR/truth, or DIR itself holding images/ and truth/), else None."""
    if truth:
        return Path(truth)
    for cand in (images.parent / "truth", images / "truth"):
        if (cand / "transforms.json").is_file():
            return cand
    return None


def _execute(steps: list[Step]) -> int:
    """Run the steps not yet done, in order; print where the report is (the eval step's output)."""
    for name, marker, args, _ in steps:
        if marker.exists():
            print(f"[{name}] up to date ({marker})")
            continue
        print(f"[{name}] nerflab {' '.join(args)}", flush=True)
        rc = subprocess.call([sys.executable, "-m", "pipeline.commands", *args])
        if rc != 0:
            print(
                f"nerflab run: step {name!r} failed (exit {rc}); fix the cause and run again to "
                "resume",
                file=sys.stderr,
            )
            return rc
    print(f"report: {steps[-1].out / 'index.html'}")
    return 0


def run_capture(
    images: str | Path | None = None,
    video: str | Path | None = None,
    preset: str = "fast",
    out: str | Path | None = None,
    frames: int = 48,
    truth: str | Path | None = None,
) -> int:
    """pose -> train -> eval on a folder of images, or frames -> pose -> train -> eval on a
    video."""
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
    return _execute(
        capture_plan(
            source, "video" if video is not None else "images", preset, out, frames, truth_dir
        )
    )


def run_pipeline(
    scene: str = "default",
    preset: str = "fast",
    poses: str = "colmap",
    out: str | Path | None = None,
    res: int = 256,
    views: int | None = None,
    spp: int = 64,
) -> int:
    if poses not in ("colmap", "true"):
        print(f"nerflab run: POSES must be colmap or true, got {poses!r}", file=sys.stderr)
        return 2
    out = Path(out or f"runs/{scene}")
    views = views or scene_views(scene)
    try:
        steps = plan(scene, preset, poses, out, res, views, spp)
    except ValueError as e:
        print(f"nerflab run: {e}", file=sys.stderr)
        return 2
    return _execute(steps)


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
