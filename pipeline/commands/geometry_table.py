"""Gather the geometry scores of the evals below a directory into one table.

Searches ROOT for eval-*/metrics.json, writes geometry.csv, geometry.json and
geometry.md (PSNR beside Chamfer-L1 and F-score against the true meshes) to OUT
(default ROOT) and prints the Markdown table. Exit status 1 when no eval was found.

Example:
  nerflab geometry-table runs/batch
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.eval.geometry import write_geometry_table


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="searched for eval-*/metrics.json (make batch's runs/batch)")
    p.add_argument("out", nargs="?", help="where geometry.{csv,json,md} go (default ROOT)")


def run(a: argparse.Namespace) -> int:
    """Write and print the table of every eval below ROOT; exit status 1 when none is found."""
    rows = write_geometry_table(a.root, a.out)
    print((Path(a.out or a.root) / "geometry.md").read_text())
    return 0 if rows else 1
