"""``nerflab capture-study``: the command line of
:mod:`pipeline.studies.artefact_study`."""

from __future__ import annotations

import argparse
import sys

from pipeline.commands.args import add_preset_argument, positive_float, positive_int
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.studies.artefact_study import cases, run_study, table, variant_names

# the text of ``nerflab capture-study --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Measure what each capture artefact costs and what each handling feature buys.

The built-in capture scene is rendered clean, with each artefact alone (lens
distortion, exposure and white-balance drift, noise, JPEG, motion blur, defocus)
and with all of them; each dataset goes through pose -> train -> eval as your own
photos would, and where a feature handles an artefact the same data runs again
with it switched off. Writes OUT/results.json and OUT/table.md (printed at the
end); each step is skipped when its output exists, so an interrupted study
resumes.

Examples:
  nerflab capture-study --quick
  nerflab capture-study --cases clean,distortion --out runs/capture-study
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", default="runs/capture-study", help="study directory (default runs/capture-study)"
    )
    p.add_argument("--res", type=positive_int, default=256, help="image width = height in pixels")
    p.add_argument("--views", type=positive_int, default=48, help="views per dataset (default 48)")
    p.add_argument("--spp", type=positive_int, default=64, help="samples per pixel (default 64)")
    p.add_argument(
        "--minutes", type=positive_float, default=5.0, help="training minutes per run (default 5)"
    )
    add_preset_argument(p)
    p.add_argument(
        "--cases", help=f"comma-separated subset of {', '.join(c.name for c in cases())}"
    )
    p.add_argument(
        "--variants", help=f"comma-separated subset of {', '.join(variant_names())} (default: all)"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="8 spp and 1 minute per run at 256 px (at 128 px COLMAP "
        "poses a third of the capture wrongly): under an hour",
    )


def run(a: argparse.Namespace) -> int:
    res, spp, minutes = (a.res, 8, 1.0) if a.quick else (a.res, a.spp, a.minutes)
    only = a.cases.split(",") if a.cases else None
    known = {c.name for c in cases()}
    if only and set(only) - known:
        print(
            f"nerflab capture-study: unknown cases {sorted(set(only) - known)} (known: "
            f"{sorted(known)})",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    variants = a.variants.split(",") if a.variants else None
    if variants and set(variants) - set(variant_names()):
        print(
            "nerflab capture-study: unknown variants "
            f"{sorted(set(variants) - set(variant_names()))} (known: {sorted(variant_names())})",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    # a NerflabError is printed by pipeline.commands.main
    rows = run_study(a.out, res, a.views, spp, minutes, a.preset, only, variants_only=variants)
    print(table(rows))
    return 0
