"""``nerflab pose``: the command line of :func:`pipeline.pose.stage.run_pose`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.core.errors import EXIT_USER_ERROR, ConfigError, NerflabError
from pipeline.pose.config import (
    CAMERA_MODELS,
    NoKnownIntrinsicsError,
    PoseConfig,
    camera_model_setting,
)
from pipeline.pose.stage import report_table, run_pose

# the text of ``nerflab pose --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Recover camera poses with COLMAP structure-from-motion and score them.

Reads a synth dataset or a folder of PNG/JPG images and writes --out, a dataset the
train stage reads unchanged: the registered views' images, transforms.json with the
recovered cameras (mean up on +Z, the farthest camera at distance 1), the COLMAP
model under colmap/, pose_report.json and meta.json. Where the true cameras are
known (a synth dataset, or --truth DIR) the poses and intrinsics are scored against
them; the truth is never used to pose. Views much blurrier than their neighbours
can be left out, and a truth-free check drops (or flags) views whose matches do not
fit their pose. The output is written whole or not at all.

Examples:
  nerflab pose data/default --out data/default-pose
  nerflab pose photos/ --out data/photos-pose --truth data/photos/truth
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = PoseConfig()
    p.add_argument("data_dir", help="a synth dataset or a folder of PNG/JPG images")
    p.add_argument("--out", required=True, help="output dataset directory (recovered poses)")
    p.add_argument(
        "--mapper",
        choices=["global", "incremental"],
        default=d.mapper,
        help="COLMAP mapper (default global)",
    )
    p.add_argument(
        "--matcher",
        choices=["exhaustive", "sequential"],
        default=d.matcher,
        help=f"feature matcher (default {d.matcher})",
    )
    p.add_argument(
        "--intrinsics",
        choices=["known", "estimate"],
        default=None,
        help="fix the known PINHOLE intrinsics from transforms.json, or estimate them "
        "(default: known when transforms.json has them)",
    )
    p.add_argument(
        "--seed", type=int, default=d.seed, help=f"COLMAP random seed (default {d.seed})"
    )
    p.add_argument(
        "--min-registered",
        type=float,
        default=d.min_registered,
        help=f"fail below this fraction of registered views (default {d.min_registered})",
    )
    p.add_argument(
        "--max-rotation-deg",
        type=float,
        default=d.max_rotation_deg,
        help="a view counts as correct against the truth when its rotation error is below this, "
        f"in degrees (default {d.max_rotation_deg:g})",
    )
    p.add_argument(
        "--max-centre-error",
        type=float,
        default=d.max_centre_error,
        help="... and its centre error below this fraction of the scene radius "
        f"(default {d.max_centre_error:g})",
    )
    p.add_argument(
        "--truth",
        metavar="DIR",
        default=None,
        help="a dataset with the true cameras of the same views (matched by file stem; e.g. "
        "synth's capture layout truth/), to score the poses and intrinsics against; never used to "
        "pose",
    )
    p.add_argument(
        "--camera-model",
        type=_camera_model,
        default=d.camera_model,
        metavar="{" + ",".join(CAMERA_MODELS) + "}",
        help="the one camera all images share, as COLMAP spells it (either case): PINHOLE; "
        "SIMPLE_RADIAL (k1); RADIAL (k1, k2); OPENCV (k1, k2, p1, p2); auto: refine RADIAL and "
        "OPENCV, keep a lens only when it lowers the reprojection error materially (OPENCV only "
        "when it beats RADIAL), then triangulate the points again with it (default auto; known "
        "intrinsics stay fixed)",
    )
    p.add_argument(
        "--undistort",
        choices=["images", "rays"],
        default=d.undistort,
        help="a lens with distortion: images: write undistorted images and a pinhole (default); "
        "rays: keep the images and write k1..p2 with camera_model OPENCV for the nerf stage to "
        "apply per ray",
    )
    p.add_argument(
        "--reject-blurry",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="leave out views much blurrier than their neighbours before matching "
        "(default: on for a bare folder of images, off for a dataset with transforms.json)",
    )
    p.add_argument(
        "--confidence",
        choices=["on", "off"],
        default="on" if d.confidence else "off",
        help="truth-free pose check: the verified matches must fit the poses; the other mapper is "
        "run on the same matches and kept when the chosen one fails the check (default on)",
    )
    p.add_argument(
        "--distrusted",
        choices=["drop", "flag"],
        default=d.distrusted,
        help="a view the check distrusts: drop it from the dataset (default) or keep it marked "
        "pose_trusted: false",
    )


def _camera_model(text: str) -> str:
    try:
        return camera_model_setting(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run(a: argparse.Namespace) -> int:
    intr = a.intrinsics
    if intr is None:
        intr = "known" if (Path(a.data_dir) / "transforms.json").is_file() else "estimate"
    cfg = PoseConfig(
        mapper=a.mapper,
        matcher=a.matcher,
        intrinsics=intr,
        seed=a.seed,
        min_registered=a.min_registered,
        max_rotation_deg=a.max_rotation_deg,
        max_centre_error=a.max_centre_error,
        camera_model=a.camera_model,
        undistort=a.undistort,
        reject_blurry=a.reject_blurry,
        confidence=a.confidence == "on",
        distrusted=a.distrusted,
    )
    try:
        report = run_pose(a.data_dir, a.out, cfg, truth_dir=a.truth)
    except NerflabError as e:
        print(f"nerflab pose: error: {e}", file=sys.stderr)
        if isinstance(e, NoKnownIntrinsicsError):
            print("nerflab pose: --intrinsics estimate estimates them", file=sys.stderr)
        for setting, flag in (
            ("distrusted='flag'", "--distrusted flag keeps them, marked"),
            ("reject_blurry=False", "--no-reject-blurry turns the blur check off"),
        ):
            if setting in str(e):
                print(f"nerflab pose: {flag}", file=sys.stderr)
        print(f"nerflab pose: no dataset was written to {a.out}", file=sys.stderr)
        return EXIT_USER_ERROR
    print(report_table(report))
    print(
        f"{a.out}: recovered dataset written ({report.get('mapper', cfg.mapper)} mapper, "
        f"{cfg.matcher} matching, {intr} intrinsics)"
    )
    return 0
