"""``nerflab multiscale``: the command line of :mod:`pipeline.studies.multiscale_study`."""

from __future__ import annotations

import argparse

from pipeline.commands.args import add_preset_argument, positive_float, positive_int
from pipeline.studies.multiscale_study import SCENES, run_study, table

# the text of ``nerflab multiscale --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
The multi-scale benchmark: how well a field holds up when the camera moves away
or the image shrinks.

Each scene is rendered at four scales (full, 1/2, 1/4, 1/8 resolution of every
view, cameras near and far, a dolly with its ground truth) and once at one
scale. The preset trains on each with anti-aliasing by pixel footprints off and
on, for the same minutes; every run is scored on each scale of its test views
and on the dolly's flicker. Writes OUT/results.json and OUT/table.md (printed
at the end); finished steps are skipped, so an interrupted study resumes.

Examples:
  nerflab multiscale
  nerflab multiscale --scenes default --minutes 1 --out runs/multiscale-quick
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", default="runs/multiscale", help="study directory (default runs/multiscale)"
    )
    p.add_argument(
        "--scenes",
        default=",".join(SCENES),
        help=f"comma-separated built-in scenes (default {','.join(SCENES)})",
    )
    p.add_argument(
        "--res", type=positive_int, default=128, help="full-scale image side (a multiple of 8)"
    )
    p.add_argument("--views", type=positive_int, default=40, help="views per dataset (default 40)")
    p.add_argument("--spp", type=positive_int, default=64, help="samples per pixel (default 64)")
    p.add_argument(
        "--minutes", type=positive_float, default=2.0, help="training minutes per run (default 2)"
    )
    add_preset_argument(p)
    p.add_argument(
        "--paper",
        action="store_true",
        help="also train the paper-small preset with its positional encoding and with mip-NeRF's "
        "integrated one on the multi-scale data",
    )


def run(a: argparse.Namespace) -> int:
    scenes = tuple(s for s in a.scenes.split(",") if s)
    settings = dict(res=a.res, views=a.views, spp=a.spp, minutes=a.minutes)
    rows = run_study(a.out, scenes, preset=a.preset, paper=a.paper, **settings)
    print(table(rows, {**settings, "preset": a.preset}), end="")
    return 0
