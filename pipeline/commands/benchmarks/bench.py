"""``nerflab bench``: the command line of :mod:`pipeline.benchmarks.regression`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.benchmarks.regression import (
    BASELINE,
    METRICS,
    SUITE,
    case_jobs,
    case_name,
    compare,
    median_or_none,
    run_case_job,
    run_suite,
    run_suite_batch,
    tolerances,
)
from pipeline.commands import args as B
from pipeline.core.fsutil import write_json_atomic
from pipeline.core.machine import machine_info
from pipeline.orchestrate.jobs import BatchError

# the text of ``nerflab bench --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Run the regression benchmarks against the committed baselines.

A fixed suite of small synthetic cases runs synth -> pose -> train -> eval and
compares quality (test PSNR/SSIM, pose error, Chamfer-L1, F-score) and speed
(times relative to a reference workload timed in the same run) with
pipeline/benchmarks/baselines.json, within tolerances taken from the baselines'
own run-to-run spread. Exit status 1 on a regression, or when the machine's speed
changed during the run. --update measures the suite --repeats times and rewrites
the baselines.

Examples:
  nerflab bench
  nerflab bench --update --repeats 3
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--update", action="store_true", help="rewrite the committed baselines")
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="suite runs for --update (noise measurement; default 3)",
    )
    p.add_argument(
        "--out", default="runs/bench", help="where the suite's runs go (default runs/bench)"
    )
    B.add_ray_arguments(p, cpus_default=None)
    p.add_argument(
        "--case", type=int, help=argparse.SUPPRESS
    )  # one case of the suite: a batch's job


def run(a: argparse.Namespace) -> int:
    out = Path(a.out)
    if a.case is not None:
        run_case_job(a.case, out)
        return 0
    if a.dry_run:
        print(
            "\n".join(
                f"{j.name}: {' '.join(j.argv[1:])} ({j.num_cpus:g} cpus)"
                for j in case_jobs(out, a.cpus_per_job)
            )
        )
        return 0

    def suite() -> dict:
        if not B.uses_ray(a):
            return run_suite(out)
        try:
            with B.jobs_bar("bench", quiet=a.quiet) as on_event:
                cfg = B.batch_config(a, out / "logs")
                return run_suite_batch(out, cfg, a.cpus_per_job, on_event)
        except BatchError as e:  # the bar is closed before the message
            print(f"make bench: error: {e}{B.ray_hint(e)}", file=sys.stderr)
            raise SystemExit(2) from None

    if a.update:
        runs = []
        for i in range(a.repeats):
            print(f"suite run {i + 1}/{a.repeats}", flush=True)
            runs.append(suite())
            missing = [case_name(c) for c in SUITE if case_name(c) not in runs[-1]["cases"]]
            if missing:
                print(
                    f"make bench-update: case(s) {', '.join(missing)} failed; baselines not "
                    "written",
                    file=sys.stderr,
                )
                return 1
        cases = {
            s: {k: median_or_none([r["cases"][s][k] for r in runs]) for k in runs[0]["cases"][s]}
            for s in runs[0]["cases"]
        }
        base = {
            "suite": SUITE,
            "cases": cases,
            "tolerance": tolerances(runs),
            "repeats": a.repeats,
            "spread": {s: {k: [r["cases"][s][k] for r in runs] for k in METRICS} for s in cases},
            "machine": machine_info(),
            "reference_s": [r["reference_s"] for r in runs],
        }
        write_json_atomic(BASELINE, base)
        print(f"baselines written to {BASELINE}")
        return 0
    if not BASELINE.is_file():
        print(f"no baselines at {BASELINE}; run `make bench-update` first", file=sys.stderr)
        return 2
    baseline = json.loads(BASELINE.read_text())
    current = suite()
    lines, failed = compare(current, baseline)
    print("\n".join(lines))
    write_json_atomic(
        out / "bench_result.json", {"current": current, "baseline": baseline, "failed": failed}
    )
    print("REGRESSION or DRIFT: see the rows above" if failed else "no regression")
    return 1 if failed else 0
