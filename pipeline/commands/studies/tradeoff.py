"""``nerflab tradeoff``: the command line of :mod:`pipeline.studies.tradeoff_study`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.commands import args as B
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.orchestrate.jobs import plan_lines
from pipeline.orchestrate.scene_batch import report
from pipeline.studies.tradeoff_study import (
    PLANS,
    SWEEP,
    Study,
    one,
    one_job,
    run_batch,
    run_study,
    study_jobs,
    synth_data,
)

# the text of ``nerflab tradeoff --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Measure test PSNR/SSIM against training time and render time.

Each configuration (the named presets, the same presets with fixed defaults, the
paper models and a sweep of the fast preset's main settings) trains once under its
largest time budget, keeping a checkpoint as training time passes each budget, and
every checkpoint is scored on held-out test views. Writes OUT/results.json,
OUT/table.md (printed at the end) and OUT/tradeoff.png (PSNR against training time
and against render time per image). Each configuration runs as a job with every
core of a machine (--workers 1: one after the other here); --dry-run prints the
plan.

Examples:
  nerflab tradeoff --quick
  nerflab tradeoff --scenes default,glossy --configs fast,balanced
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/tradeoff", help="study directory (default runs/tradeoff)")
    p.add_argument(
        "--quick", action="store_true", help="a few minutes: fast, fast-fixed and paper-small only"
    )
    p.add_argument(
        "--scenes", default="default", help="comma-separated built-in scenes (default: default)"
    )
    p.add_argument("--res", type=B.positive_int, default=200, help="image width = height in pixels")
    p.add_argument("--configs", help="comma-separated subset of configurations")
    p.add_argument(
        "--test-views",
        type=B.positive_int,
        default=4,
        help="test views scored per checkpoint (default 4)",
    )
    p.add_argument(
        "--lr-schedule",
        choices=["steps", "time"],
        default="steps",
        help="time: each configuration's learning rate decays over its largest budget; steps: "
        "over the preset's decay steps (default steps)",
    )
    B.add_ray_arguments(p, cpus_default=None)
    p.add_argument("--one", nargs="+", help=argparse.SUPPRESS)
    p.add_argument(
        "--result", help=argparse.SUPPRESS
    )  # with --one: keep its result there (a batch job)
    p.add_argument(
        "--synth", nargs=3, help=argparse.SUPPRESS
    )  # SCENE DATA_DIR RES: a batch's dataset job


def run(a: argparse.Namespace) -> int:
    if a.one:
        name, data, run_dir, budgets, n_test, *rest = a.one
        sched = rest[0] if rest else "steps"
        b = [float(x) for x in budgets.split(",")]
        r = (
            one_job(name, data, run_dir, b, int(n_test), sched, Path(a.result))
            if a.result
            else one(name, data, run_dir, b, int(n_test), sched)
        )
        print(json.dumps(r))
        return 0
    if a.synth:
        synth_data(a.synth[0], Path(a.synth[1]), int(a.synth[2]))
        return 0
    plan = dict(PLANS["quick" if a.quick else "default"])
    if a.configs:
        names = a.configs.split(",")
        unknown = [n for n in names if n not in SWEEP]
        if unknown:
            print(
                f"nerflab tradeoff: error: unknown configurations {unknown}; choose from "
                f"{sorted(SWEEP)}",
                file=sys.stderr,
            )
            return EXIT_USER_ERROR
        plan = {n: PLANS["default"].get(n, [60, 120]) for n in names}
    # the study's own arguments, the same for its jobs, its batch and its run here
    study = Study(Path(a.out), a.scenes.split(","), a.res, plan, a.test_views, a.lr_schedule)
    try:
        if a.dry_run:
            jobs = study_jobs(study, a.cpus_per_job, a.gpus_per_job or 0.0)
            print("\n".join(plan_lines(jobs)))
            return 0
        if B.uses_ray(a):
            with B.jobs_bar("tradeoff", quiet=a.quiet) as on_event:
                batch, results = run_batch(
                    study,
                    B.batch_config(a, Path(a.out) / "logs"),
                    a.cpus_per_job,
                    a.gpus_per_job or 0.0,
                    on_event,
                )
            report(batch, "nerflab tradeoff")
        else:
            results = run_study(study)
    except NerflabError as e:
        print(f"nerflab tradeoff: error: {e}{B.ray_hint(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    print((Path(a.out) / "table.md").read_text())
    return 0 if any(c["rows"] for s in results["scenes"].values() for c in s) else 1
