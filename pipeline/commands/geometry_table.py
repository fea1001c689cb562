"""The command-line front of ``pipeline.eval.geometry``."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.eval.geometry import write_geometry_table


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="searched for eval-*/metrics.json (make batch's runs/batch)")
    p.add_argument("out", nargs="?", help="where geometry.{csv,json,md} go (default ROOT)")


def run(a: argparse.Namespace) -> int:
    """``python -m pipeline.eval.geometry ROOT [OUT]``: the table of every eval below ROOT (exit 1: none found)."""
    rows = write_geometry_table(a.root, a.out)
    print((Path(a.out or a.root) / "geometry.md").read_text())
    return 0 if rows else 1
