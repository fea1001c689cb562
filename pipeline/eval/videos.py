"""Videos of a trained run along a camera path: ``nerflab render RUN --path orbit --video out.mp4``
and the orbit and depth videos of the eval report.

The path comes from the training cameras (:mod:`nerf.export.camera_paths`), the frames from
:func:`nerf.export.images.open_path`, the encoding from
:class:`pipeline.pose.video_frames.VideoWriter`. A frame is the sRGB colour, or its z-depth coloured
(:func:`depth_colours`), or both side by side (colour | depth).

Depth colours: z-depth ``z`` (along the optical axis) over a range ``[z_near, z_far]`` fixed for the
whole video, so colours compare across frames, maps to ``s = (z_far - z) / (z_far - z_near)`` in
``[0, 1]`` (near: 1, warm; far: 0, cold) through Google's polynomial fit of the Turbo colour map;
pixels without a surface (opacity below :data:`nerf.inference.OPACITY_FOR_DEPTH`, ``z = 0``) are
black. The range is that of the first frame's surfaces (1st to 99th percentile, widened by
:data:`DEPTH_RANGE_MARGIN` of its width on each side; :func:`frame_z_range`), or, when the first
frame shows too little surface, all the run's box can hold seen from the path
(:func:`nerf.export.images.box_z_range`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from nerf.export.images import PathFrame, PathRender, open_path, path_camera
from pipeline.core import imageio
from pipeline.core.errors import DatasetError
from pipeline.pose.video_frames import VideoWriter

log = logging.getLogger(__name__)

Panel = Literal["colour", "depth", "both"]  # what a video frame shows

# Turbo, polynomial fit (A. Mikhailov, Google AI blog 2019): channel = c0 + c1 s + ... + c5 s^5
_TURBO = np.array(
    [
        [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
        [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
        [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
    ]
)


def turbo(s: np.ndarray) -> np.ndarray:
    """``[..., 3]`` float in [0, 1]: the Turbo colour of ``s`` ``[...]`` (clipped to [0, 1])."""
    s = np.clip(np.asarray(s, np.float64), 0.0, 1.0)[..., None]
    powers = s ** np.arange(6)  # [..., 6]
    return np.clip(powers @ _TURBO.T, 0.0, 1.0)


def depth_colours(z_depth: np.ndarray, z_range: tuple[float, float]) -> np.ndarray:
    """``[h, w, 3]`` uint8: ``z_depth`` ``[h, w]`` coloured over ``z_range`` (module docstring); 0
    is black."""
    near, far = z_range
    if not far > near:
        raise ValueError(f"the depth range must have far > near; got {z_range}")
    rgb = turbo((far - z_depth) / (far - near))
    rgb[z_depth <= 0] = 0.0
    return np.round(rgb * 255).astype(np.uint8)


DEPTH_RANGE_MARGIN = 0.15
MIN_DEPTH_PIXELS = 16  # a first frame with fewer surface pixels gives no depth range


def frame_z_range(frame: PathFrame, fallback: tuple[float, float]) -> tuple[float, float]:
    """``(near, far)`` of the depth colours from ``frame``'s surfaces (module docstring), else
    ``fallback``."""
    z = frame.z_depth[frame.z_depth > 0]
    if z.size < MIN_DEPTH_PIXELS:
        return fallback
    lo, hi = np.percentile(z, [1, 99])
    pad = DEPTH_RANGE_MARGIN * (hi - lo) + 1e-6 * max(abs(hi), 1e-12)
    return float(max(lo - pad, 1e-6 * hi)), float(hi + pad)


def colour_u8(frame: PathFrame) -> np.ndarray:
    """``[h, w, 3]`` uint8 sRGB of the frame's linear colour."""
    return np.round(np.clip(imageio.srgb_from_linear(frame.rgb), 0, 1) * 255).astype(np.uint8)


def video_frame(frame: PathFrame, panel: Panel, z_range: tuple[float, float]) -> np.ndarray:
    """``[h, w, 3]`` (``[h, 2w, 3]`` for ``both``: colour | depth) uint8 of one rendered frame."""
    if panel == "colour":
        return colour_u8(frame)
    if panel == "depth":
        return depth_colours(frame.z_depth, z_range)
    return np.concatenate([colour_u8(frame), depth_colours(frame.z_depth, z_range)], 1)


@dataclass(frozen=True)
class VideoSettings:
    """What a path video is made of."""

    path: Literal["orbit", "spiral"] = "orbit"  # the camera path (nerf.export.camera_paths)
    fps: float = 30.0  # frames per second
    seconds: float = 4.0  # length; frames = round(fps * seconds), at least 1
    # frames at most this many pixels per side (None: the training camera's size)
    max_side: int | None = None

    @property
    def n_frames(self) -> int:
        return max(1, int(round(self.fps * self.seconds)))


# the eval report's (small, fast)
REPORT_VIDEO = VideoSettings(path="orbit", fps=10.0, seconds=3.0, max_side=128)
VIDEO_MULTIPLE = 16  # frame sides are multiples of this (H.264 macroblocks: no rescaling by ffmpeg)


def write_path_videos(
    render: PathRender,
    outputs: dict[Path, Panel],
    fps: float,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Render every frame of ``render`` once and encode it into each video of ``outputs`` (path ->
    panel).

    Returns what was written: frames, fps, the frame size, render seconds per frame (each and
    median), the depth range and the checkpoint step.
    """
    n = len(render.poses)
    times = []
    with (
        contextlib.ExitStack() as stack
    ):  # every video is renamed into place only when all frames went well
        writers = [
            (stack.enter_context(VideoWriter(path, fps)), panel) for path, panel in outputs.items()
        ]
        z_range = render.z_range
        for k in range(n):
            frame = render.frame(k)
            times.append(frame.seconds)
            if k == 0:
                z_range = frame_z_range(frame, render.z_range)
            for w, panel in writers:
                w.add(video_frame(frame, panel, z_range))
            if progress:
                progress(k + 1, n)
    return {
        "videos": {str(p): panel for p, panel in outputs.items()},
        "frames": n,
        "fps": fps,
        "size": [render.cam.w, render.cam.h],
        "render_s_per_frame": times,
        "render_s_median": float(np.median(times)),
        "z_range": list(z_range),
        "checkpoint_step": render.checkpoint_step,
    }


def render_video(
    run_dir: str | Path,
    out: str | Path,
    settings: VideoSettings = VideoSettings(),
    with_depth: bool = False,
    data_dir: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    allow_outside_root: bool = False,
) -> dict:
    """One video of ``run_dir`` along ``settings.path``: colour, or colour | depth with
    ``with_depth`` (``allow_outside_root``: :func:`~nerf.export.images.open_path`'s)."""
    render = open_path(
        run_dir,
        settings.path,
        settings.n_frames,
        data_dir,
        settings.max_side,
        VIDEO_MULTIPLE,
        allow_outside_root,
    )
    return write_path_videos(
        render, {Path(out): "both" if with_depth else "colour"}, settings.fps, progress
    )


# the report's videos are made smaller (fewer pixels, then fewer frames) to render in this (seconds)
REPORT_BUDGET_S = 12.0
MIN_REPORT_FRAMES = 6


def fit_to_budget(render: PathRender, budget_s: float) -> tuple[PathRender, str | None]:
    """``render`` with smaller frames (sides down to one :data:`VIDEO_MULTIPLE`), then fewer (evenly
    taken, at least :data:`MIN_REPORT_FRAMES`), so that its frames take about ``budget_s`` to
    render; and what was reduced (None: nothing).

    A frame's time ``t`` grows with its pixels (rays): ``t(side) = t(side_0) (side / side_0)^2``;
    it is measured at half the side (a quarter of the cost; small frames pay relatively more fixed
    costs, so this errs towards smaller videos) as the shorter of two frames (a shared CPU makes
    single timings noisy), after a warm-up frame of one :data:`VIDEO_MULTIPLE` side (the first
    render of a process pays for setting up its kernels and threads).
    """
    n = len(render.poses)
    side0 = max(render.cam.w, render.cam.h)
    dataclasses.replace(render, cam=path_camera(render.cam, VIDEO_MULTIPLE)).frame(0)  # warm-up
    probe = dataclasses.replace(render, cam=path_camera(render.cam, max(side0 // 2, 1)))
    t = (
        min(probe.frame(0).seconds, probe.frame(n // 2).seconds)
        * (side0 / max(probe.cam.w, probe.cam.h)) ** 2
    )
    if t * n <= budget_s:
        return render, None
    full = (render.cam.w, render.cam.h, t)
    small = side0 * math.sqrt(budget_s / (t * n))
    side = max(VIDEO_MULTIPLE, int(small // VIDEO_MULTIPLE) * VIDEO_MULTIPLE)
    render = dataclasses.replace(render, cam=path_camera(render.cam, side, VIDEO_MULTIPLE))
    t *= (max(render.cam.w, render.cam.h) / side0) ** 2
    if t * n > budget_s:
        keep = max(MIN_REPORT_FRAMES, int(budget_s // max(t, 1e-9)))
        idx = np.round(np.arange(keep) * n / keep).astype(int)
        render = dataclasses.replace(render, poses=render.poses[idx])
    note = (
        f"a {full[0]}x{full[1]} frame takes about {full[2]:.2f} s ({full[2] * n:.0f} s for {n} "
        f"frames, over the {budget_s:g} s budget): {render.cam.w}x{render.cam.h}, "
        f"{len(render.poses)} frames"
    )
    return render, note


def write_report_videos(
    run_dir: str | Path,
    out_dir: Path,
    settings: VideoSettings = REPORT_VIDEO,
    budget_s: float = REPORT_BUDGET_S,
) -> dict:
    """``orbit.mp4`` (colour) and ``depth.mp4`` (depth colours) in ``out_dir`` from one render of
    the path, made smaller where they would take longer than ``budget_s`` (:func:`fit_to_budget`;
    the videos keep their length in seconds); what :func:`write_path_videos` returns with the file
    names relative to ``out_dir``, ``reduced`` (what was made smaller, or None) and ``wall_s`` (the
    seconds it all took, loading included); or ``{"skipped": why}`` when the run's training cameras
    cannot be read (the dataset moved)."""
    t0 = time.perf_counter()
    try:
        render = open_path(
            run_dir, settings.path, settings.n_frames, None, settings.max_side, VIDEO_MULTIPLE
        )
    except DatasetError as e:
        log.warning("no videos in the report: %s", e)
        return {"skipped": f"the training cameras cannot be read: {e}"}
    render, reduced = fit_to_budget(render, budget_s)
    if reduced:
        log.info("report videos: %s", reduced)
    fps = len(render.poses) / settings.seconds
    info = write_path_videos(
        render, {out_dir / "orbit.mp4": "colour", out_dir / "depth.mp4": "depth"}, fps
    )
    return {
        **info,
        "videos": {"orbit": "orbit.mp4", "depth": "depth.mp4"},
        "path": settings.path,
        "seconds": settings.seconds,
        "reduced": reduced,
        "wall_s": time.perf_counter() - t0,
    }
