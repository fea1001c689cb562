"""Videos: the depth colours, the encoder (frames decoded back), ``nerflab render --video`` and the
report's orbit and depth videos."""

from __future__ import annotations

import dataclasses
import json

import imageio_ffmpeg
import numpy as np
import pytest

from nerf.export.images import PathFrame, PathRender, box_z_range, path_camera
from nerf.types import SceneBox
from pipeline.commands.main import main
from pipeline.core.conventions import Pinhole, look_at_opengl
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.eval.evaluation import run_eval
from pipeline.eval.report import video_section
from pipeline.eval.videos import depth_colours, fit_to_budget, frame_z_range, turbo
from pipeline.pose.video_frames import VideoError, VideoWriter, probe


def decode(path) -> np.ndarray:
    """``[n, h, w, 3]`` uint8 frames of a video."""
    reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(reader)
    w, h = meta["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])


# --- colours --------------------------------------------------------------------------------------


def test_turbo_runs_from_dark_through_blue_and_green_to_dark_red():
    dark, blue, mid, hi = turbo(np.array([0.0, 0.15, 0.5, 1.0]))
    assert dark.max() < 0.2  # dark at 0
    assert blue[2] > 0.9 and blue[2] > 2 * blue[0]  # then blue
    assert mid[1] > 0.9  # bright green-yellow in the middle
    assert hi[0] > 0.4 and hi[0] > 5 * hi[2]  # dark red at 1
    assert turbo(np.array(-3.0)).tolist() == turbo(np.array(0.0)).tolist()  # clipped


def test_depth_colours_near_warm_far_cold_and_no_surface_black():
    z = np.array([[1.0, 3.0, 0.0]])
    c = depth_colours(z, (1.0, 3.0))
    assert c.dtype == np.uint8 and c.shape == (1, 3, 3)
    np.testing.assert_array_equal(c[0, 0], np.round(turbo(np.array(1.0)) * 255))  # nearest -> s = 1
    np.testing.assert_array_equal(
        c[0, 1], np.round(turbo(np.array(0.0)) * 255)
    )  # farthest -> s = 0
    assert c[0, 2].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="far > near"):
        depth_colours(z, (2.0, 2.0))


def test_depth_range_is_the_first_frames_surfaces_widened_or_the_box_without_them():
    z = np.zeros((10, 10), np.float32)
    z[2:8, 2:8] = np.linspace(2.0, 3.0, 36).reshape(6, 6)
    frame = PathFrame(np.zeros((10, 10, 3)), (z > 0).astype(np.float32), z, 0.0)
    near, far = frame_z_range(frame, (1.0, 9.0))
    lo, hi = np.percentile(z[z > 0], [1, 99])
    assert near == pytest.approx(lo - 0.15 * (hi - lo), rel=1e-5) and far == pytest.approx(
        hi + 0.15 * (hi - lo), rel=1e-5
    )
    empty = PathFrame(
        np.zeros((10, 10, 3)), np.zeros((10, 10)), np.zeros((10, 10), np.float32), 0.0
    )
    assert frame_z_range(empty, (1.0, 9.0)) == (1.0, 9.0)


def test_box_z_range_bounds_the_z_depth_of_every_box_corner():
    box = SceneBox((-1.0, -0.5, 0.0), (1.0, 0.5, 0.8))
    poses = np.stack(
        [
            look_at_opengl((4 * np.cos(a), 4 * np.sin(a), 1.5), box.centre.numpy())
            for a in (0.0, 1.0, 2.5)
        ]
    )
    near, far = box_z_range(poses, box)
    corners = np.array(
        [
            [x, y, z]
            for x in (box.lo[0], box.hi[0])
            for y in (box.lo[1], box.hi[1])
            for z in (box.lo[2], box.hi[2])
        ]
    )
    z = np.einsum("pni,ni->pn", corners[:, None] - poses[:, :3, 3], -poses[:, :3, 2])
    assert near <= z.min() and z.max() <= far
    assert far - near == pytest.approx(
        np.ptp(np.einsum("ni,ni->n", box.centre.numpy() - poses[:, :3, 3], -poses[:, :3, 2]))
        + np.linalg.norm(np.subtract(box.hi, box.lo))
    )


def test_path_camera_keeps_the_field_of_view_at_sides_of_a_multiple():
    cam = Pinhole(100.0, 100.0, 50.0, 40.0, 100, 80)
    small = path_camera(cam, 64, 16)
    assert (small.w, small.h) == (64, 48) and small.w % 16 == 0 and small.h % 16 == 0
    assert small.w / small.fl_x == pytest.approx(
        cam.w / cam.fl_x
    )  # the same horizontal field of view
    assert path_camera(cam) == cam  # no size asked: the camera itself


# --- the encoder ----------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(32, 48), (31, 33)])
def test_video_writer_frames_decode_back(tmp_path, size):
    h, w = size
    colours = [(230, 30, 30), (30, 230, 30), (30, 30, 230), (128, 128, 128)]
    out = tmp_path / "v.mp4"
    with VideoWriter(out, fps=8) as video:
        for c in colours:
            video.add(np.broadcast_to(np.array(c, np.uint8), (h, w, 3)).copy())
    assert video.size == (w + w % 2, h + h % 2)  # odd sides padded by one edge row / column
    info = probe(out)
    assert (info.n_frames, info.width, info.height) == (
        4,
        w + w % 2,
        h + h % 2,
    ) and info.fps == pytest.approx(8)
    frames = decode(out)
    means = frames.reshape(4, -1, 3).mean(1)
    np.testing.assert_allclose(
        means, np.array(colours), atol=12
    )  # H.264 in yuv420p: a few levels off
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]  # no temporary left beside it


def test_video_writer_refuses_and_leaves_nothing(tmp_path):
    with pytest.raises(VideoError, match="cannot write a .gif video"):
        VideoWriter(tmp_path / "v.gif", fps=8)
    with pytest.raises(RuntimeError, match="stop"):
        with VideoWriter(tmp_path / "v.mp4", fps=8) as video:
            video.add(np.zeros((16, 16, 3), np.uint8))
            raise RuntimeError("stop")
    with pytest.raises(VideoError, match="frame 1 is 32x16"):
        with VideoWriter(tmp_path / "w.mp4", fps=8) as video:
            video.add(np.zeros((16, 16, 3), np.uint8))
            video.add(np.zeros((16, 32, 3), np.uint8))
    with pytest.raises(VideoError, match="no frames"):
        with VideoWriter(tmp_path / "x.mp4", fps=8):
            pass
    assert list(tmp_path.iterdir()) == []


@dataclasses.dataclass(frozen=True)
class TimedRender(PathRender):
    """A path whose frames take ``per_pixel_s`` per pixel (nothing is rendered)."""

    per_pixel_s: float = 0.0

    def frame(self, k: int) -> PathFrame:
        h, w = self.cam.h, self.cam.w
        return PathFrame(
            np.zeros((h, w, 3), np.float32),
            np.zeros((h, w), np.float32),
            np.zeros((h, w), np.float32),
            self.per_pixel_s * w * h,
        )


def timed_render(per_pixel_s: float, n: int = 20) -> TimedRender:
    poses = np.stack(
        [
            look_at_opengl((4 * np.cos(a), 4 * np.sin(a), 1.0), (0, 0, 0))
            for a in 2 * np.pi * np.arange(n) / n
        ]
    )
    return TimedRender(
        None,
        None,
        1024,
        poses,
        Pinhole(64.0, 64.0, 32.0, 32.0, 64, 64),
        (1.0, 5.0),
        0,
        "fp32",
        per_pixel_s,
    )


@pytest.mark.parametrize(
    "per_pixel_s, side, frames",
    [
        (1e-5, 64, 20),  # 0.04 s a frame, 0.8 s in all: as asked
        (1e-3, 16, 20),  # 4.1 s a frame, 82 s: sqrt(12 / 82) * 64 = 24 -> 16 px, 20 x 0.26 s fits
        (1e-2, 16, 6),  # 41 s a frame: at 16 px 2.6 s a frame, 4 would fit, 6 are the fewest
    ],
)
def test_report_videos_fit_their_time_budget(per_pixel_s, side, frames):
    render, note = fit_to_budget(timed_render(per_pixel_s), budget_s=12.0)
    assert (render.cam.w, render.cam.h, len(render.poses)) == (side, side, frames)
    assert (note is None) == (side == 64)
    if frames < 20:  # evenly taken from the 20
        full = timed_render(per_pixel_s).poses
        np.testing.assert_array_equal(
            render.poses, full[np.round(np.arange(frames) * 20 / frames).astype(int)]
        )


# --- a trained run (tiny_run, from tests/pipeline/conftest.py) ------------------------------------


@pytest.mark.parametrize("path", ["orbit", "spiral"])
def test_render_video_cli_writes_colour_and_depth_side_by_side(tiny_run, tmp_path, capsys, path):
    out = tmp_path / f"{path}.mp4"
    assert (
        main(
            [
                "render",
                str(tiny_run),
                "--path",
                path,
                "--video",
                str(out),
                "--fps",
                "6",
                "--seconds",
                "1",
                "--with-depth",
                "--max-side",
                "32",
                "-q",
            ]
        )
        == 0
    )
    assert f"6 frames of the {path} path at 32x32 (colour | depth)" in capsys.readouterr().out
    frames = decode(out)
    assert frames.shape == (6, 32, 64, 3)
    colour, depth = frames[..., :32, :].astype(float), frames[..., 32:, :].astype(float)
    assert colour.std() > 5 and depth.std() > 5  # the sphere is in view, its depth coloured
    # the depth panel is coloured on the sphere and black around it (no surface)
    centre, corner = depth[:, 12:20, 12:20].sum(-1).mean(), depth[:, :3, :3].sum(-1).mean()
    assert centre > 150 and corner < centre / 3, (centre, corner)


def test_render_video_refuses_out_and_video_together(tiny_run, tmp_path, capsys):
    assert (
        main(
            [
                "render",
                str(tiny_run),
                "--video",
                str(tmp_path / "v.mp4"),
                "--out",
                str(tmp_path / "o"),
                "-q",
            ]
        )
        == EXIT_USER_ERROR
    )
    assert "give one of them" in capsys.readouterr().err
    assert main(["render", str(tiny_run), "-q"]) == EXIT_USER_ERROR
    assert "--out (a directory of images) is required" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_report_embeds_the_orbit_and_depth_videos(tiny_run, tmp_path):
    from pipeline.eval.videos import REPORT_VIDEO

    m = run_eval(tiny_run, tmp_path / "eval", limit=1)
    v = m["videos"]
    n = REPORT_VIDEO.n_frames
    assert v["videos"] == {"orbit": "orbit.mp4", "depth": "depth.mp4"} and v["frames"] == n == 30
    for name in ("orbit.mp4", "depth.mp4"):
        assert probe(tmp_path / "eval" / name).n_frames == n
    page = (tmp_path / "eval" / "index.html").read_text()
    assert "src='orbit.mp4'" in page and "src='depth.mp4'" in page
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["videos"]["frames"] == n


def test_report_without_videos_has_no_video_section():
    assert video_section({"skipped": "not asked for"}) == "" and video_section(None) == ""
    page = video_section(
        {
            "videos": {"orbit": "orbit.mp4"},
            "frames": 3,
            "size": [32, 16],
            "path": "orbit",
            "render_s_median": 0.5,
        }
    )
    assert (
        "<video id='video-orbit' src='orbit.mp4' width='128'" in page
        and "3 frames of the orbit path at 32x16" in page
    )
