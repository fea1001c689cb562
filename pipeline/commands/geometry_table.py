"""``nerflab geometry-table``: :func:`pipeline.eval.geometry.write_geometry_table`."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.eval.geometry import write_geometry_table

# the text of ``nerflab geometry-table --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Gather the geometry scores of the evals below a directory into one table.

Searches ROOT for eval-*/metrics.json, writes geometry.csv, geometry.json and
geometry.md (PSNR beside Chamfer-L1 and F-score against the true meshes) to --out
(default ROOT) and prints the Markdown table. Exit status 1 when no eval was found.

Example:
  nerflab geometry-table runs/batch
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="searched for eval-*/metrics.json (make batch's runs/batch)")
    p.add_argument("--out", help="the directory geometry.{csv,json,md} go to (default: ROOT)")
    p.add_argument("out_dir", nargs="?", help=argparse.SUPPRESS)  # --out's place until now


def run(a: argparse.Namespace) -> int:
    """Write and print the table of every eval below ROOT; exit status 1 when none is found."""
    out = a.out or a.out_dir
    rows = write_geometry_table(a.root, out)
    print((Path(out or a.root) / "geometry.md").read_text())
    return 0 if rows else 1
