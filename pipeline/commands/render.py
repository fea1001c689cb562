"""``nerflab render``: images (:func:`nerf.export.images.render_run`) or a path video
(:func:`pipeline.eval.videos.render_video`) of a trained run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nerf.data.frame_paths import OutsideRootError
from nerf.export.camera_paths import PATH_KINDS
from nerf.export.images import render_run
from pipeline.commands.args import add_renamed, positive_float, positive_int, progress_bar
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.eval.videos import VideoSettings, render_video
from pipeline.pose.video_frames import VIDEO_FORMATS

# the text of ``nerflab render --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Render images or a video from a trained run.

Images: the test views (or --split) of the dataset the run was trained on, or
--frames views along a camera path around the training cameras (--path orbit or
spiral), written to the directory --out. Video: an --out ending in .mp4 (H.264)
or .webm renders a path (orbit by default) into that file; --with-depth puts
colour and depth side by side. Render chunks estimated not to fit in memory are
refused before any weights are read, unless the run was trained with
--allow-large.

Examples:
  nerflab render runs/default --out renders/test
  nerflab render runs/default --out orbit.mp4 --seconds 6 --with-depth
"""


def _image_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument(
        "--out",
        help="a directory of images, or a video file of a camera path (.mp4: H.264, .webm: VP9; "
        "--path, default orbit)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--split",
        default="test",
        choices=["train", "val", "test"],
        help="dataset views to render (default test)",
    )
    g.add_argument(
        "--path",
        choices=PATH_KINDS,
        help="render a camera path instead of dataset views (dolly: far to near towards the "
        "centre; orbit: a circle at the training "
        "cameras' mean distance and height; spiral: rising and sinking between their elevations)",
    )
    p.add_argument(
        "--frames",
        type=positive_int,
        default=40,
        help="frames written along the --path (default 40)",
    )
    p.add_argument("--data", help="dataset directory (default: the one the run was trained on)")
    p.add_argument("--limit", type=positive_int, help="render only the first N views (1 or more)")
    p.add_argument(
        "--scale",
        type=positive_float,
        default=1.0,
        help="render each camera at 1/S of its resolution, its pixel footprint S times larger "
        "(2, 4, 8: a multi-scale benchmark's coarser scales; below 1: larger images; default 1)",
    )
    p.add_argument(
        "--allow-outside-root",
        action="store_true",
        help="read images the dataset names outside its own directory (absolute or ../ paths; "
        "refused by default unless the run was trained with --allow-outside-root)",
    )


def render_images(a: argparse.Namespace) -> int:
    if a.out is None:
        print(
            "nerflab render: error: --out (a directory of images) is required, or a video file: "
            "--out orbit.mp4",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    # a NerflabError is printed by pipeline.commands.main (the bar closed first)
    with progress_bar(a.quiet, "render", "view") as progress:
        info = render_run(
            a.run_dir,
            a.out,
            split=a.split,
            path=a.path,
            n_frames=a.frames,
            data_dir=a.data,
            limit=a.limit,
            progress=progress,
            allow_outside_root=a.allow_outside_root,
            scale=a.scale,
        )
    print(
        f"{a.out}: {len(info['frames'])} views, {info['render_s_median']:.2f} s per view (median)"
    )
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``nerflab render``'s flags and the video ones."""
    _image_arguments(p)
    v = p.add_argument_group("video (--out FILE.mp4 or FILE.webm)")
    v.add_argument("--video", help=argparse.SUPPRESS)  # the video's file until --out took it
    v.add_argument(
        "--fps", type=positive_float, default=30.0, help="video frames per second (default 30)"
    )
    v.add_argument(
        "--seconds",
        type=positive_float,
        default=4.0,
        help="video length in seconds (default 4); frames = fps x seconds",
    )
    v.add_argument(
        "--with-depth", action="store_true", help="colour and z-depth side by side (colour | depth)"
    )
    v.add_argument(
        "--res",
        type=positive_int,
        help="video frames at most this many pixels along the longer side (default: the training "
        "camera's size)",
    )
    add_renamed(v, "--max-side", "--res", type=positive_int)


def is_video_file(out: str | None) -> bool:
    """Whether ``--out`` names a video file (a known video suffix), not a directory of images."""
    return out is not None and Path(out).suffix.lower() in VIDEO_FORMATS


def run(a: argparse.Namespace) -> int:
    """``nerflab render``: images, or with ``--video`` a video of a path."""
    try:
        return _render(a)
    except OutsideRootError as e:
        print(f"nerflab render: error: {e}", file=sys.stderr)
        print("nerflab render: --allow-outside-root reads them anyway", file=sys.stderr)
        return EXIT_USER_ERROR


def _render(a: argparse.Namespace) -> int:
    """:func:`run` (a NerflabError is printed by pipeline.commands.main)."""
    if a.video is not None and a.out is not None:
        print(
            "nerflab render: error: --out and --video both name the output: give one of them",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    video = a.video or (a.out if is_video_file(a.out) else None)
    if video is None:
        return render_images(a)
    settings = VideoSettings(path=a.path or "orbit", fps=a.fps, seconds=a.seconds, max_side=a.res)
    with progress_bar(a.quiet, f"video {settings.path}", "frame", settings.n_frames) as progress:
        info = render_video(
            a.run_dir, video, settings, a.with_depth, a.data, progress, a.allow_outside_root
        )
    w, h = info["size"]
    print(
        f"{video}: {info['frames']} frames of the {settings.path} path at {w}x{h}"
        f"{' (colour | depth)' if a.with_depth else ''}, {settings.fps:g} fps; "
        f"{info['render_s_median']:.2f} s per frame (median)"
    )
    return 0
