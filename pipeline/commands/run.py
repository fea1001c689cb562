"""``nerflab run``: the command line of :mod:`pipeline.orchestrate.runner`."""

from __future__ import annotations

import argparse
import sys

from pipeline.commands.args import (
    add_pipeline_arguments,
    add_preset_argument,
    positive_float,
    positive_int,
)
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.orchestrate.runner import StaleStepError, run_capture, run_pipeline

# the text of ``nerflab run --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Run the whole pipeline on a built-in scene, or on a capture of your own.

A scene: synth -> pose -> train -> eval into --out (default runs/SCENE): data/,
pose/, nerf-PRESET-POSES/ (the run) and eval-PRESET-POSES/ (metrics and report).
A capture: --images DIR (a folder of photos) runs pose -> train -> eval on it,
--video FILE extracts the sharpest frames first; --truth DIR scores the poses
against known cameras. A step is skipped when its output is complete and was made
from the same inputs and arguments (each output's step.json holds their
fingerprint), so running the same command again resumes where it stopped; an
output made from other inputs (another video, --res, --frames, preset or scene)
is refused, naming what changed, unless --force, which redoes that step and every
step after it.

Examples:
  nerflab run --scene default --preset fast
  nerflab run --images photos/ --out runs/photos
  nerflab run --video capture.mp4 --frames 48 --out runs/capture
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="default", help="built-in scene or a .toml/.yaml scene file")
    add_preset_argument(p)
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
        type=positive_int,
        default=48,
        help="with --video: frames kept (the sharpest per window; default 48)",
    )
    cap.add_argument(
        "--truth",
        metavar="DIR",
        help="a dataset with the true cameras, to score the poses "
        "(default: a capture layout's truth/ beside DIR)",
    )
    steps = p.add_argument_group("the steps")
    steps.add_argument(
        "--seed",
        type=int,
        help="the seed of every step: synth's renders and the training (default: 0 for synth, "
        "the preset's for training)",
    )
    steps.add_argument("--iters", type=positive_int, help="training steps (default: the preset's)")
    steps.add_argument(
        "--minutes", type=positive_float, help="stop the training after this many minutes"
    )
    steps.add_argument(
        "--no-videos", action="store_true", help="no orbit and depth videos in the report"
    )
    steps.add_argument(
        "--force",
        action="store_true",
        help="redo a step whose output was made from other inputs or arguments, and every step "
        "after it (default: refuse it)",
    )


def step_words(a: argparse.Namespace) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The words ``run`` adds to the train and the eval command lines: ``--iters``, ``--minutes``
    and ``--seed`` where given (a seed not given leaves the training's own, so earlier runs'
    fingerprints still match), ``--no-videos``."""
    train = (
        (("--iters", str(a.iters)) if a.iters else ())
        + (("--minutes", str(a.minutes)) if a.minutes else ())
        + (("--seed", str(a.seed)) if a.seed is not None else ())
    )
    return train, (("--no-videos",) if a.no_videos else ())


def run(a: argparse.Namespace) -> int:
    train, evaluate = step_words(a)
    try:
        if a.images or a.video:
            return run_capture(
                a.images, a.video, a.preset, a.out, a.frames, a.truth, train, evaluate, a.force
            )
        return run_pipeline(
            a.scene,
            a.preset,
            a.poses,
            a.out,
            a.res,
            a.views,
            a.spp,
            a.seed or 0,
            train,
            evaluate,
            a.force,
        )
    except StaleStepError as e:
        print(f"nerflab run: error: {e}", file=sys.stderr)
        print("nerflab run: --force redoes it, and every step after it", file=sys.stderr)
        return EXIT_USER_ERROR
