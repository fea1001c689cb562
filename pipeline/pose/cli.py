"""``nerflab pose``: COLMAP structure-from-motion, scored against the true cameras when known."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.core.errors import EXIT_USER_ERROR, NerflabError

from .stage import NoKnownIntrinsicsError, PoseConfig, report_table, run_pose


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = PoseConfig()
    p.add_argument("data_dir", help="a synth dataset or a folder of PNG/JPG images")
    p.add_argument("--out", required=True, help="output dataset directory (recovered poses)")
    p.add_argument("--mapper", choices=["global", "incremental"], default=d.mapper, help="COLMAP mapper (default global)")
    p.add_argument("--matcher", choices=["exhaustive", "sequential"], default=d.matcher, help="feature matcher")
    p.add_argument("--intrinsics", choices=["known", "estimate"], default=None,
                   help="fix the known PINHOLE intrinsics from transforms.json, or estimate them "
                        "(default: known when transforms.json has them)")
    p.add_argument("--seed", type=int, default=d.seed, help="COLMAP random seed")
    p.add_argument("--min-registered", type=float, default=d.min_registered,
                   help=f"fail below this fraction of registered views (default {d.min_registered})")
    p.add_argument("--max-rotation-deg", type=float, default=d.max_rotation_deg, help="correct-view rotation threshold")
    p.add_argument("--max-centre-error", type=float, default=d.max_centre_error,
                   help="correct-view centre threshold, fraction of the scene radius")


def run(a: argparse.Namespace) -> int:
    intr = a.intrinsics
    if intr is None:
        intr = "known" if (Path(a.data_dir) / "transforms.json").is_file() else "estimate"
    cfg = PoseConfig(mapper=a.mapper, matcher=a.matcher, intrinsics=intr, seed=a.seed, min_registered=a.min_registered,
                     max_rotation_deg=a.max_rotation_deg, max_centre_error=a.max_centre_error)
    try:
        report = run_pose(a.data_dir, a.out, cfg)
    except NerflabError as e:
        print(f"nerflab pose: error: {e}", file=sys.stderr)
        if isinstance(e, NoKnownIntrinsicsError):
            print("nerflab pose: --intrinsics estimate estimates them", file=sys.stderr)
        print(f"nerflab pose: no dataset was written to {a.out}", file=sys.stderr)
        return EXIT_USER_ERROR
    print(report_table(report))
    print(f"{a.out}: recovered dataset written ({cfg.mapper} mapper, {cfg.matcher} matching, {intr} intrinsics)")
    return 0
