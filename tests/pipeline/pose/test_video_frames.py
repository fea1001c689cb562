"""Video frames for the pose stage: one frame per window, the sharp one, named in time order."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.pose.video_frames import VideoError, extract_frames, windows

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")


def _blur(img: np.ndarray, r: int) -> np.ndarray:
    out = img.astype(np.float64)
    for axis in (0, 1):
        out = sum(np.roll(out, s, axis) for s in range(-r, r + 1)) / (2 * r + 1)
    return out.astype(np.uint8)


def _write_video(path, n=24, blurred=(), size=96):
    rng = np.random.default_rng(0)
    base = (rng.uniform(0, 255, (size, size * 2, 3))).astype(np.uint8)
    base = _blur(base, 1)  # some texture at every scale
    writer = imageio_ffmpeg.write_frames(
        str(path), (size, size), fps=12, quality=9, macro_block_size=16
    )
    writer.send(None)
    for i in range(n):
        frame = np.ascontiguousarray(base[:, i * 2 : i * 2 + size])
        writer.send(_blur(frame, 3) if i in blurred else frame)
    writer.close()


def test_windows_split_evenly():
    w = windows(10, 4)
    assert w.tolist() == [0, 0, 0, 1, 1, 2, 2, 2, 3, 3]
    assert windows(3, 8).tolist() == [0, 1, 2]  # fewer frames than asked: every frame


def test_sharpest_frame_of_each_window_is_kept(tmp_path):
    video = tmp_path / "walk.mp4"
    blurred = {
        0,
        1,
        2,
        4,
        5,
        6,
        8,
        9,
        10,
    }  # in each window of 4 frames, only the last one (3, 7, 11) is sharp...
    _write_video(video, n=24, blurred=blurred | {12, 13, 14, 16, 17, 18, 20, 21, 22})
    summary = extract_frames(video, tmp_path / "frames", target=6)
    assert [f["frame"] for f in summary["frames"]] == [3, 7, 11, 15, 19, 23]
    files = sorted(p.name for p in (tmp_path / "frames").glob("*.png"))
    assert files == [f"frame_{i:05d}.png" for i in (3, 7, 11, 15, 19, 23)]
    on_disk = json.loads((tmp_path / "frames" / "frames.json").read_text())
    assert on_disk["n_frames"] == 24 and on_disk["target"] == 6


def test_unreadable_video_is_named(tmp_path):
    bad = tmp_path / "not_a_video.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(VideoError, match="not_a_video.mp4"):
        extract_frames(bad, tmp_path / "frames")
    assert not (tmp_path / "frames").exists()  # nothing half-written
    with pytest.raises(VideoError, match="not found"):
        extract_frames(tmp_path / "missing.mp4", tmp_path / "frames")


def test_frames_are_decoded_once_and_a_wrong_header_count_is_survived(tmp_path, monkeypatch):
    from pipeline.pose import video_frames as V

    path = tmp_path / "walk.mp4"
    _write_video(path, n=24)
    monkeypatch.setattr(
        imageio_ffmpeg,
        "count_frames_and_secs",
        lambda *a, **k: pytest.fail("the extraction decoded the video a second time to count it"),
    )
    assert V.probe(path, exact=False).n_frames == 24  # 2 s at 12 fps
    for est in (20, 30):  # a header that says fewer or more frames than there are
        monkeypatch.setattr(V, "estimated_frames", lambda meta, est=est: est)
        summary = extract_frames(path, tmp_path / f"frames{est}", target=6)
        assert summary["n_frames"] == 24
        kept = [f["frame"] for f in summary["frames"]]
        assert kept == sorted(kept) and len(set(f["window"] for f in summary["frames"])) == len(
            kept
        )
        assert 5 <= len(kept) <= 6 and kept[-1] >= 20  # the frames past the estimate still count
