"""Run the whole pipeline on a built-in scene, or on a capture of your own.

A scene: synth -> pose -> train -> eval into --out (default runs/SCENE): data/,
pose/, nerf-PRESET-POSES/ (the run) and eval-PRESET-POSES/ (metrics and report).
A capture: --images DIR (a folder of photos) runs pose -> train -> eval on it,
--video FILE extracts the sharpest frames first; --truth DIR scores the poses
against known cameras. Each step is skipped when its output exists, so running
the same command again resumes where it stopped.

Examples:
  nerflab run --scene default --preset fast
  nerflab run --images photos/ --out runs/photos
  nerflab run --video capture.mp4 --frames 48 --out runs/capture
"""

from __future__ import annotations

import argparse

from pipeline.commands.args import add_pipeline_arguments
from pipeline.orchestrate.runner import run_capture, run_pipeline


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="default", help="built-in scene (default: default)")
    p.add_argument("--preset", default="fast", help="training preset (default fast)")
    add_pipeline_arguments(p, "output root (default runs/SCENE)")
    cap = p.add_argument_group("a user's capture instead of a synth scene")
    cap.add_argument(
        "--images",
        metavar="DIR",
        help="a folder of PNG/JPG photos: pose -> train -> eval (no synth)",
    )
    cap.add_argument("--video", metavar="FILE", help="a video: frames -> pose -> train -> eval")
    cap.add_argument(
        "--frames",
        type=int,
        default=48,
        help="with --video: frames kept (the sharpest per window; default 48)",
    )
    cap.add_argument(
        "--truth",
        metavar="DIR",
        help="a dataset with the true cameras, to score the poses "
        "(default: a capture layout's truth/ beside DIR)",
    )


def run(a: argparse.Namespace) -> int:
    if a.images or a.video:
        return run_capture(a.images, a.video, a.preset, a.out, a.frames, a.truth)
    return run_pipeline(a.scene, a.preset, a.poses, a.out, a.res, a.views, a.spp)
