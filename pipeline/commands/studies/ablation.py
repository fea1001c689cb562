"""``nerflab ablation``: the command line of :mod:`pipeline.studies.ablation_study`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pipeline.commands import args as B
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.orchestrate.jobs import plan_lines
from pipeline.orchestrate.scene_batch import report
from pipeline.studies.ablation_study import (
    PROTOCOLS,
    _say,
    check_study,
    run_job,
    run_study,
    run_study_batch,
    step_rate,
    study_jobs,
)

# the text of ``nerflab ablation --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Run the NeRF paper's ablation study (Table 2) on built-in synth scenes.

Each row switches a component off (positional encoding, view dependence,
hierarchical sampling), trains on fewer images, or uses fewer or more frequencies;
the rows run on the paper's model and on the fast hash-grid field (--models).
--protocol paper uses the paper's settings (a GPU's work); cpu scales images,
steps, batch and network down the same way for every row; --quick is a small CPU
protocol that takes minutes. Writes OUT/table.md (printed at the end). The rows
run as jobs; running the same command again resumes an interrupted study, and
--dry-run prints the jobs with their estimated times.

Examples:
  nerflab ablation --quick
  nerflab ablation --out runs/ablation-cpu --protocol cpu --models paper
"""


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument(
        "--out",
        default="runs/ablation",
        help="study directory (table.md and the runs of its rows)",
    )
    ap.add_argument(
        "--protocol",
        choices=["cpu", "paper"],
        default="cpu",
        help="paper: the paper's settings (a GPU's work); cpu: scaled down for a CPU (default)",
    )
    ap.add_argument("--quick", action="store_true", help="a small CPU protocol (minutes)")
    ap.add_argument("--scenes", help="comma-separated built-in scenes (default: default,glossy)")
    ap.add_argument("--models", default="paper,fast", help="paper, fast or both (default)")
    B.add_ray_arguments(ap)
    ap.add_argument(
        "--job", nargs="+", help=argparse.SUPPRESS
    )  # one job of the batch: synth SCENE | row M S R K


def print_plan(a: argparse.Namespace, protocol: str) -> int:
    """The study's jobs, resources and estimates (``--dry-run``), and the rates the estimates
    use."""
    scenes = check_study(
        protocol, a.scenes.split(",") if a.scenes else None, tuple(a.models.split(","))
    )
    jobs = study_jobs(
        Path(a.out), protocol, scenes, tuple(a.models.split(",")), B.cpus_per_job(a), a.gpus_per_job
    )
    p = PROTOCOLS[protocol]
    device = "gpu" if any(j.num_gpus for j in jobs) else "cpu"
    print(
        f"ablation study, protocol {protocol}: {p.steps} steps of {p.batch} rays per row, "
        f"{p.res // p.downscale}^2 images, scenes {', '.join(scenes)}; rows on {device}"
    )
    for m in a.models.split(","):
        rate, source = step_rate(m, device, p)
        print(
            f"  estimate for {m}: {rate:.3f} s/step ({source}); training only, scoring adds little"
        )
    print("\n".join(plan_lines(jobs)))
    return 0


def run(a: argparse.Namespace) -> int:
    protocol = "quick" if a.quick else a.protocol
    logging.getLogger("nerf.trainer").setLevel(logging.WARNING)
    try:
        if a.job:
            print(json.dumps(run_job(Path(a.out), protocol, a.job[0], a.job[1:])))
            return 0
        if a.dry_run:
            return print_plan(a, protocol)
        scenes = a.scenes.split(",") if a.scenes else None
        models = tuple(a.models.split(","))
        if B.uses_ray(a):
            with B.jobs_bar("ablation", quiet=a.quiet) as on_event:
                batch, res = run_study_batch(
                    Path(a.out),
                    protocol,
                    scenes,
                    models,
                    B.batch_config(a, Path(a.out) / "logs"),
                    B.cpus_per_job(a),
                    a.gpus_per_job,
                    log=_say,
                    progress=on_event,
                )
            report(batch, "nerflab ablation")
            if res is None:
                print(
                    "nerflab ablation: the table waits for every row; run the same command again "
                    "to resume",
                    file=sys.stderr,
                )
                return 1
        else:
            res = run_study(Path(a.out), protocol, scenes, models, log=_say)
    except NerflabError as e:
        print(f"nerflab ablation: error: {e}{B.ray_hint(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    print((Path(a.out) / "table.md").read_text())
    return 0 if res["models"] else 1
