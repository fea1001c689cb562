"""``nerflab roofline``: the command line of :mod:`pipeline.benchmarks.limits`."""

from __future__ import annotations

import argparse

from pipeline.benchmarks.limits import (
    BUSY_LOAD,
    PRESETS,
    format_report,
    load_average,
    measure,
    report_json,
)
from pipeline.benchmarks.step_speed import machine_line
from pipeline.commands import args as B
from pipeline.core.fsutil import write_json_atomic
from pipeline.core.machine import machine_info

# the text of ``nerflab roofline --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Show this machine's compute and memory limits beside the fast field's step costs.

Measures matrix-multiply throughput (fp32, and bf16 where the CPU has it), memory
bandwidth and random-gather rate, then times real training steps of the fast
preset phase by phase (march, encode, MLP, composite, backward, optimizer) and
reports how close each phase comes to its limit. Other work on the machine makes
the numbers low and noisy; the command warns when the load is high.

Example:
  nerflab roofline --quick --out runs/roofline.json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quick", action="store_true", help="small sizes and few repeats (a few seconds)"
    )
    p.add_argument("--out", metavar="FILE.json", help="write the report here (JSON)")
    B.add_renamed(p, "--json", "--out")


def run(a: argparse.Namespace) -> int:
    cfg = PRESETS["quick" if a.quick else "default"]
    m = machine_info()
    load = load_average()
    print(machine_line(m), flush=True)
    if load is not None and load > BUSY_LOAD:
        print(
            f"warning: load average {load:.2f} before the run: other work shares the CPU, so the "
            "limits and timings below are low and noisy (small multi-threaded GEMMs suffer most)",
            flush=True,
        )
    rep = measure(cfg)
    for line in format_report(rep):
        print(line)
    if a.out:
        write_json_atomic(a.out, {**report_json(rep, cfg, m), "load_average_before": load})
    return 0
