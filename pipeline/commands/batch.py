"""``nerflab batch``: scenes x presets as jobs (:mod:`pipeline.orchestrate.scene_batch`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.commands.args import (
    _split,
    add_pipeline_arguments,
    add_ray_arguments,
    batch_config,
    cpus_per_job,
    per_name,
    positive_float,
    positive_int,
    preset_list,
    preset_names,
    ray_hint,
    run_with_bar,
)
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.eval.geometry import write_geometry_table
from pipeline.orchestrate.jobs import plan_lines
from pipeline.orchestrate.runner import summarize
from pipeline.orchestrate.scene_batch import pipeline_jobs, report

# the text of ``nerflab batch --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Run scenes x presets through synth -> pose -> train -> eval as parallel jobs.

Every step of every run is a job: on a local Ray on this machine, on a Ray cluster
(--ray-address), or one after the other (--workers 1); the synth and pose steps of
a scene are shared by its presets. Writes OUT/SCENE/ per scene (data, pose,
nerf-PRESET-POSES, eval-PRESET-POSES), then summary.{csv,json,md} over every run
and geometry.{csv,json,md} (PSNR beside the geometry scores); per-job logs and
batch.json go to OUT/logs. A finished step is never rerun, so an interrupted batch
resumes where it stopped; --dry-run prints the plan instead.

Examples:
  nerflab batch --scenes default,glossy --presets fast --out runs/batch
  nerflab batch --presets fast,balanced --minutes fast=2,balanced=4 --dry-run
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenes",
        default="default,glossy",
        help="comma-separated scenes (default: default,glossy)",
    )
    p.add_argument(
        "--presets",
        type=preset_list,
        default="fast",
        help=f"comma-separated training presets, of {', '.join(preset_names())} (default: fast)",
    )
    add_pipeline_arguments(p, "output root (default runs/batch)", "runs/batch")
    p.add_argument(
        "--iters",
        type=per_name(positive_int),
        help="training steps (default: the preset's), or per preset: fast=1500,balanced=3000",
    )
    p.add_argument(
        "--minutes",
        type=per_name(positive_float),
        help="stop each training after this many minutes, or per preset: fast=2,balanced=4",
    )
    add_ray_arguments(p)


def run(a: argparse.Namespace) -> int:
    out = Path(a.out)
    try:
        jobs = pipeline_jobs(
            _split(a.scenes),
            a.presets,
            a.poses,
            out,
            a.res,
            a.views,
            a.spp,
            a.iters,
            a.minutes,
            cpus_per_job(a),
            a.gpus_per_job,
        )
        if a.dry_run:
            print("\n".join(plan_lines(jobs)))
            return 0
        result = run_with_bar(jobs, batch_config(a, out / "logs"), "batch", a.quiet)
    except NerflabError as e:
        print(f"nerflab batch: error: {e}{ray_hint(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    report(result, "nerflab batch")
    rows = summarize(out)
    print((out / "summary.md").read_text())
    write_geometry_table(out)  # PSNR beside Chamfer-L1 and F-score (pipeline.eval.geometry)
    print((out / "geometry.md").read_text())
    print(f"jobs: {out / 'logs' / 'batch.json'} (per-job logs beside it)")
    return result.exit_code or (0 if rows else 1)
