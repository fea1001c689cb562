"""Gather the evals below a directory into one table.

Searches ROOT for eval-*/metrics.json, writes summary.csv, summary.json and
summary.md to OUT (default ROOT) and prints the Markdown table. Exit status 1 when
no eval was found.

Example:
  nerflab summarize runs/batch
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.orchestrate.runner import summarize


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "root", help="directory searched for eval-*/metrics.json (e.g. make batch's runs/batch)"
    )
    p.add_argument(
        "out", nargs="?", help="where summary.csv, summary.json and summary.md go (default ROOT)"
    )


def run(a: argparse.Namespace) -> int:
    """Write the summary files, print the Markdown table; exit status 1 when no run was found."""
    rows = summarize(a.root, a.out)
    print((Path(a.out or a.root) / "summary.md").read_text())
    return 0 if rows else 1
