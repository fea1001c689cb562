"""Frames for the pose stage from a video: the sharpest frame of each window, a target count; and
:class:`VideoWriter`, which encodes frames into a video (``nerflab render --video``, the report's
videos).

The only module that imports ``imageio_ffmpeg`` (a bundled ffmpeg binary, decoding every format it
knows). The video is cut into ``target`` windows of equal length in frame order; from each the frame
with the highest sharpness (the variance of the Laplacian of its grey image,
:func:`pipeline.pose.sharpness.laplacian_variance`, on a copy at most ``SCORE_SIDE`` pixels wide) is
kept, so a shaken frame loses to its sharper neighbours. Frames are decoded once, streamed: only the
best frame of the current window is held in memory. The windows are cut by the frame count the
header gives (duration x rate); frames past it join the last window, and frames.json records the
count decoded.

Output: ``OUT/frame_00000.png ...`` (8-bit sRGB RGB, named by the frame index in the video, so name
order is time order) and ``OUT/frames.json`` (the video, its frame count and rate, each window's
chosen frame with its time and sharpness), written into a staging directory renamed onto ``OUT``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_directory, atomic_path, write_json_atomic
from pipeline.pose.sharpness import laplacian_variance

log = logging.getLogger(__name__)

SCORE_SIDE = (
    480  # frames are scored on a copy at most this wide (the score compares neighbours only)
)
DEFAULT_TARGET = 48


class VideoError(NerflabError, ValueError):
    """A video that cannot be read, or an extraction that cannot give frames; names the file."""


@dataclass(frozen=True)
class VideoInfo:
    n_frames: int
    fps: float
    width: int
    height: int


def probe(path: Path, exact: bool = True) -> VideoInfo:
    """Frame count, rate and size of ``path``. ``exact``: the count from decoding the video once;
    else from its header (duration x rate, :func:`estimated_frames`), without decoding, exact only
    when it says nothing."""
    import imageio_ffmpeg

    if not path.is_file():
        raise VideoError(f"{path}: video not found")
    try:
        reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = next(reader)
        reader.close()
        n_frames = estimated_frames(meta) if not exact else None
        if n_frames is None:
            n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    except (OSError, RuntimeError, StopIteration) as e:
        raise VideoError(
            f"{path}: cannot decode as a video: {str(e).strip().splitlines()[-1] if str(e) else e}"
        ) from e
    w, h = meta["size"]
    return VideoInfo(int(n_frames), float(meta.get("fps") or 0.0), int(w), int(h))


def estimated_frames(meta: dict) -> int | None:
    """Frames of a video from its header's ``duration`` and ``fps`` (imageio-ffmpeg's metadata);
    None when either is missing or not positive."""
    duration, fps = meta.get("duration"), meta.get("fps")
    if not duration or not fps or duration <= 0 or fps <= 0:
        return None
    return max(1, round(float(duration) * float(fps)))


def windows(n_frames: int, target: int) -> np.ndarray:
    """``[n_frames]`` window index of every frame: ``min(target, n_frames)`` runs of (near) equal
    length."""
    k = max(1, min(target, n_frames))
    return (np.arange(n_frames) * k) // max(n_frames, 1)


def window_of_frame(index: int, window_of: np.ndarray) -> int:
    """The window of frame ``index``; frames past the estimated count belong to the last window."""
    return int(window_of[min(index, len(window_of) - 1)])


def frame_score(rgb: np.ndarray) -> float:
    """Sharpness of an ``[h, w, 3]`` uint8 frame, on a copy at most :data:`SCORE_SIDE` wide."""
    step = max(1, int(np.ceil(rgb.shape[1] / SCORE_SIDE)))
    return laplacian_variance(rgb[::step, ::step].astype(np.float64) / 255.0)


def extract_frames(
    video: str | Path, out_dir: str | Path, target: int = DEFAULT_TARGET, progress=None
) -> dict:
    """Write the sharpest frame of each of ``target`` windows of ``video`` into ``out_dir`` (see
    module docstring); returns what frames.json holds. ``progress(done, total)`` is called per
    frame."""
    import imageio_ffmpeg

    video, out_dir = Path(video), Path(out_dir)
    if target < 2:
        raise VideoError(
            f"{video}: a target of {target} frames cannot be posed; ask for 2 or more (20+ in "
            "practice)"
        )
    info = probe(video, exact=False)  # the header's count: the frames are decoded once, here
    if info.n_frames < 2:
        raise VideoError(
            f"{video}: the video has {info.n_frames} frame(s); the pose stage needs at least 2"
        )
    window_of = windows(info.n_frames, target)
    chosen: list[dict] = []
    best: tuple[float, int, np.ndarray] | None = None
    w, h = info.width, info.height
    with atomic_directory(out_dir) as tmp:

        def flush(entry: tuple[float, int, np.ndarray]) -> None:
            score, index, rgb = entry
            name = f"frame_{index:05d}.png"
            Image.fromarray(rgb).save(tmp / name)
            chosen.append(
                {
                    "file": name,
                    "frame": index,
                    "time_s": index / info.fps if info.fps else None,
                    "window": window_of_frame(index, window_of),
                    "sharpness": score,
                }
            )

        reader = imageio_ffmpeg.read_frames(str(video), pix_fmt="rgb24")
        next(reader)  # the metadata
        index = -1
        for index, raw in enumerate(reader):
            rgb = np.frombuffer(raw, np.uint8).reshape(h, w, 3)
            score = frame_score(rgb)
            if best is not None and window_of_frame(best[1], window_of) != window_of_frame(
                index, window_of
            ):
                flush(best)
                best = None
            if best is None or score > best[0]:
                best = (score, index, rgb.copy())
            if progress:
                progress(index + 1, max(info.n_frames, index + 1))
        reader.close()
        n_decoded = index + 1
        if n_decoded != info.n_frames:
            log.info(
                "%s: %d frames decoded, %d estimated from its duration",
                video,
                n_decoded,
                info.n_frames,
            )
        if best is not None:
            flush(best)
        if len(chosen) < 2:
            raise VideoError(f"{video}: only {index + 1} frame(s) could be decoded")
        summary = {
            "video": str(video),
            "n_frames": n_decoded,
            "fps": info.fps,
            "size": [w, h],
            "target": target,
            "rule": "the sharpest frame (variance of the Laplacian) of each of "
            f"{len(chosen)} equal windows",
            "frames": chosen,
        }
        write_json_atomic(tmp / "frames.json", summary)
    log.info("%s: %d of %d frames kept", video, len(chosen), n_decoded)
    return summary


VIDEO_CODECS = {
    ".mp4": "libx264",
    ".webm": "libvpx-vp9",
}  # container (by suffix) -> the codec browsers play
VIDEO_FORMATS = {".mp4": "mp4", ".webm": "webm"}


class VideoWriter:
    """Encode ``[h, w, 3]`` uint8 sRGB frames into ``path`` (``.mp4``: H.264, ``.webm``: VP9;
    yuv420p), written to a temporary beside it and renamed into place when the writer is closed
    without error.

    Frames of odd width or height are padded by one edge row or column (yuv420p needs even sizes);
    every frame must have the size of the first. Use as a context manager::

        with VideoWriter(out / "orbit.mp4", fps=12) as video:
            for frame in frames:
                video.add(frame)
    """

    def __init__(self, path: str | Path, fps: float, quality: float = 7.0):
        self.path = Path(path)
        if self.path.suffix.lower() not in VIDEO_CODECS:
            raise VideoError(
                f"{self.path}: cannot write a {self.path.suffix or 'suffix-less'} video "
                f"(known: {', '.join(VIDEO_CODECS)})"
            )
        if not fps > 0:
            raise VideoError(f"{self.path}: frames per second must be more than 0, got {fps}")
        self.fps, self.quality = float(fps), quality
        self.n_frames = 0
        self.size: tuple[int, int] | None = None  # (w, h) as encoded
        self._atomic = None
        self._gen = None

    def __enter__(self) -> "VideoWriter":
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        return self

    def add(self, frame: np.ndarray) -> None:
        """Append one ``[h, w, 3]`` uint8 frame."""
        import imageio_ffmpeg

        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise VideoError(
                f"{self.path}: a frame must be [h, w, 3] uint8; got {frame.shape} {frame.dtype}"
            )
        frame = np.pad(
            frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge"
        )
        size = (frame.shape[1], frame.shape[0])
        if self._gen is None:
            suffix = self.path.suffix.lower()
            self.size = size
            self._gen = imageio_ffmpeg.write_frames(
                str(self._tmp),
                size,
                fps=self.fps,
                codec=VIDEO_CODECS[suffix],
                quality=self.quality,
                macro_block_size=1,
                output_params=["-f", VIDEO_FORMATS[suffix]]
                + (["-movflags", "+faststart"] if suffix == ".mp4" else []),
            )
            self._gen.send(None)
        elif size != self.size:
            raise VideoError(
                f"{self.path}: frame {self.n_frames} is {size[0]}x{size[1]}, the video "
                f"{self.size[0]}x{self.size[1]}"
            )
        self._gen.send(np.ascontiguousarray(frame))
        self.n_frames += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if self._gen is not None:
                self._gen.close()
            if exc_type is None and self.n_frames == 0:
                raise VideoError(f"{self.path}: no frames to write")
        except BaseException as e:
            self._atomic.__exit__(type(e), e, e.__traceback__)
            raise
        return bool(self._atomic.__exit__(exc_type, exc, tb))
