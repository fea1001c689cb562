"""``nerflab summarize``: :func:`pipeline.orchestrate.runner.summarize` of a directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.orchestrate.runner import summarize

# the text of ``nerflab summarize --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Gather the evals below a directory into one table.

Searches ROOT for eval-*/metrics.json, writes summary.csv, summary.json and
summary.md to --out (default ROOT) and prints the Markdown table. Exit status 1 when
no eval was found.

Example:
  nerflab summarize runs/batch
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "root", help="directory searched for eval-*/metrics.json (e.g. make batch's runs/batch)"
    )
    p.add_argument(
        "--out", help="the directory summary.csv, summary.json and summary.md go to (default: ROOT)"
    )
    p.add_argument("out_dir", nargs="?", help=argparse.SUPPRESS)  # --out's place until now


def run(a: argparse.Namespace) -> int:
    """Write the summary files, print the Markdown table; exit status 1 when no run was found."""
    out = a.out or a.out_dir
    rows = summarize(a.root, out)
    print((Path(out or a.root) / "summary.md").read_text())
    return 0 if rows else 1
