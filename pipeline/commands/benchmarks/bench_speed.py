"""``nerflab bench-speed``: the command line of
:mod:`pipeline.benchmarks.step_speed`."""

from __future__ import annotations

import argparse
import json

from pipeline.benchmarks.step_speed import VARIANTS, machine_line, one, run_all, summarise
from pipeline.commands import args as B
from pipeline.core.fsutil import write_json_atomic
from pipeline.core.machine import machine_info

# the text of ``nerflab bench-speed --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Measure the training-step and render speed of the fields, straightforward vs fused.

Seconds per training step, rays per second, peak memory and render time of a
direct transcription of the paper's MLP in fp32 beside nerflab's field in fp32 and
in bf16 (where the CPU has bf16 units), for a paper-sized and a small field, each
in a fresh process so that its peak memory is its own. --out writes the rows and
the machine they ran on.

Example:
  nerflab bench-speed --quick --out runs/bench-speed.json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quick", action="store_true", help="1024 rays only, fewer steps, small renders"
    )
    p.add_argument(
        "--out", metavar="FILE.json", help="write the rows and the machine they ran on here (JSON)"
    )
    B.add_renamed(p, "--json", "--out")
    p.add_argument(
        "--one",
        nargs=6,
        metavar=("VARIANT", "IMPL", "PREC", "RAYS", "STEPS", "SIDES"),
        help=argparse.SUPPRESS,
    )


def run(a: argparse.Namespace) -> int:
    if a.one:
        v, impl, prec, n, steps, sides = a.one
        print(
            json.dumps(
                one(v, impl, prec, int(n), int(steps), [int(s) for s in sides.split(",") if s])
            )
        )
        return 0

    m = machine_info()
    print(machine_line(m))
    print(
        f"variants: paper = {VARIANTS['paper'].field.depth}x{VARIANTS['paper'].field.width}, "
        f"{VARIANTS['paper'].sampling.n_coarse}+{VARIANTS['paper'].sampling.n_fine} samples; small "
        f"= {VARIANTS['small'].field.depth}x{VARIANTS['small'].field.width}, "
        f"{VARIANTS['small'].sampling.n_coarse}+{VARIANTS['small'].sampling.n_fine} samples"
    )
    rows = run_all(a.quick)
    for line in summarise(rows):
        print(line)
    if a.out:
        write_json_atomic(a.out, {"machine": m, "rows": rows})
    return 0
