"""``nerflab frames``: the command line of :mod:`pipeline.pose.video_frames`."""

from __future__ import annotations

from tqdm import tqdm

from pipeline.commands.args import positive_int
from pipeline.pose.video_frames import DEFAULT_TARGET, extract_frames

# the text of ``nerflab frames --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Extract frames from a video for the pose stage: the sharpest of each window.

The video (any format ffmpeg decodes: mp4, mov, webm, ...) is cut into --frames
windows of equal length, and the sharpest frame of each is written to --out as
frame_NNNNN.png (numbered by its place in the video, so name order is time order),
with frames.json recording the video, its frame count and rate and each frame kept.

Example:
  nerflab frames capture.mp4 --out data/capture/images --frames 48
"""


def add_arguments(p) -> None:
    p.add_argument("video", help="a video file (any format ffmpeg decodes: mp4, mov, webm, ...)")
    p.add_argument("--out", required=True, help="output folder of frames (PNG) and frames.json")
    p.add_argument(
        "--frames",
        type=positive_int,
        default=DEFAULT_TARGET,
        help="how many frames to keep: the sharpest of each of this many equal windows (default "
        f"{DEFAULT_TARGET})",
    )


def run(a) -> int:
    """``nerflab frames VIDEO --out DIR``: the frames the pose stage reads."""
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if a.quiet:
            return
        if bar is None:
            bar = tqdm(total=total, desc="frames", unit="frame")
        bar.update(1)

    try:
        summary = extract_frames(a.video, a.out, a.frames, progress)
    finally:
        if bar is not None:
            bar.close()
    print(
        f"{a.out}: {len(summary['frames'])} of {summary['n_frames']} frames of {a.video} "
        f"(the sharpest of each window)"
    )
    return 0
