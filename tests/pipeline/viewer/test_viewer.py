"""The live viewer: camera conversions and points (pure), then the page in headless Chromium."""

from __future__ import annotations

import base64
import io
import json
import math
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from nerf import config as C
from nerf.trainer import train
from pipeline.core.conventions import look_at_opengl
from pipeline.viewer.server import (
    box_segments,
    dataset_sparse_points,
    matrix_from_quaternion,
    pose_from_viser,
    quaternion_from_matrix,
    viewer_camera,
    viser_from_pose,
)
from tests.helpers import TINY_FAST, random_rotation

# --- pure parts -----------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_quaternions_round_trip(seed):
    r = random_rotation(np.random.default_rng(seed))
    q = quaternion_from_matrix(r)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(matrix_from_quaternion(q), r, atol=1e-12)


def test_quaternion_of_a_half_turn():
    # 180 degrees about z: w = 0, the branch without a positive trace
    np.testing.assert_allclose(
        np.abs(quaternion_from_matrix(np.diag([-1.0, -1.0, 1.0]))), [0, 0, 0, 1], atol=1e-12
    )


def test_viser_camera_round_trips_and_looks_the_same_way():
    pose = look_at_opengl((2.0, -3.0, 1.5), (0.1, 0.2, 0.0))
    wxyz, position = viser_from_pose(pose)
    np.testing.assert_allclose(pose_from_viser(wxyz, position), pose, atol=1e-12)
    # viser's (OpenCV) +Z is nerflab's (OpenGL) -Z: the viewing direction; its +Y (down) our -Y
    r_cv = matrix_from_quaternion(wxyz)
    np.testing.assert_allclose(r_cv[:, 2], -pose[:3, 2], atol=1e-12)
    np.testing.assert_allclose(r_cv[:, 1], -pose[:3, 1], atol=1e-12)


@pytest.mark.parametrize("aspect", [1.0, 16 / 9, 0.75])
def test_viewer_camera_has_the_browser_field_of_view(aspect):
    fov_y = math.radians(50)
    cam = viewer_camera(fov_y, aspect, 64)
    assert max(cam.w, cam.h) == 64 and cam.w / cam.h == pytest.approx(aspect, rel=0.05)
    # the top and bottom pixel edges subtend fov_y: tan(fov_y / 2) = (h / 2) / fl_y
    assert math.atan(cam.h / 2 / cam.fl_y) * 2 == pytest.approx(fov_y)
    assert cam.fl_x == cam.fl_y and (cam.cx, cam.cy) == (cam.w / 2, cam.h / 2)
    with pytest.raises(ValueError, match="fov_y"):
        viewer_camera(0.0, aspect, 64)


def test_box_segments_are_the_twelve_edges():
    seg = box_segments((0, 0, 0), (1, 2, 3))
    assert seg.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    np.testing.assert_allclose(lengths, [1] * 4 + [2] * 4 + [3] * 4)
    assert {tuple(p) for p in seg.reshape(-1, 3)} == {
        (x, y, z) for x in (0, 1) for y in (0, 2) for z in (0, 3)
    }


def test_sparse_points_of_a_pose_dataset_are_mapped_into_its_frame(tmp_path):
    """points3D.txt is in COLMAP's frame; x = applied_scale * (applied_transform @ [p, 1])."""
    transform = np.hstack([random_rotation(np.random.default_rng(3)), [[0.5], [-1.0], [2.0]]])
    scale = 0.25
    p = np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 4.0]])
    (tmp_path / "transforms.json").write_text(
        json.dumps({"applied_transform": transform.tolist(), "applied_scale": scale, "frames": []})
    )
    txt = tmp_path / "colmap" / "sparse" / "0" / "text"
    txt.mkdir(parents=True)
    (txt / "points3D.txt").write_text(
        "# 3D point list\n"
        + "".join(f"{k} {x} {y} {z} 10 20 30 0.5 1 2\n" for k, (x, y, z) in enumerate(p))
    )
    pts = dataset_sparse_points(tmp_path)
    np.testing.assert_allclose(
        pts.xyz, scale * (p @ transform[:, :3].T + transform[:, 3]), atol=1e-12
    )
    assert pts.rgb.tolist() == [[10, 20, 30]] * 2
    assert dataset_sparse_points(tmp_path / "nowhere") is None


# --- the page -------------------------------------------------------------------------------------


def chromium_path() -> str | None:
    return (
        shutil.which("chromium")
        or shutil.which("chromium-browser")
        or shutil.which("google-chrome")
    )


def screenshot(
    url: str, out_png: Path, user_dir: Path, ready, size=(960, 640), timeout_s: float = 60.0
) -> dict:
    """Open ``url`` in headless Chromium, wait until ``ready()`` (server-side state), give the page
    a moment to draw, and write a screenshot; returns what the page reported (canvas count and
    size).

    Chrome DevTools over its websocket (the ``websockets`` package viser brings)."""
    from websockets.sync.client import connect

    proc = subprocess.Popen(
        [
            chromium_path(),
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--no-first-run",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={user_dir}",
            f"--window-size={size[0]},{size[1]}",
            "--remote-debugging-port=0",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        port_file = user_dir / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while not port_file.is_file() or not port_file.read_text().strip():
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(
                    "chromium did not start: "
                    f"{proc.stderr.read().decode()[-2000:] if proc.poll() else ''}"
                )
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = json.loads(
            urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read()
        )
        ws_url = next(p["webSocketDebuggerUrl"] for p in pages if p.get("type") == "page")
        with connect(ws_url, max_size=None, open_timeout=10) as ws:
            counter = iter(range(1, 10**6))

            def call(method: str, **params) -> dict:
                i = next(counter)
                ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv(timeout=timeout_s))
                    if msg.get("id") == i:
                        return msg.get("result", {})

            call("Page.enable")
            call("Page.navigate", url=url)
            while not ready():
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"the viewer at {url} did not render for the browser in {timeout_s} s"
                    )
                time.sleep(0.1)
            time.sleep(1.5)  # the frame is sent; let the page draw it
            info = call(
                "Runtime.evaluate",
                returnByValue=True,
                expression=(
                    "JSON.stringify([...document.querySelectorAll('canvas')]"
                    ".map(c => [c.width, c.height]))"
                ),
            )
            shot = call("Page.captureScreenshot", format="png")
        out_png.write_bytes(base64.b64decode(shot["data"]))
        return {"canvases": json.loads(info["result"]["value"])}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_viewer_page_shows_the_cameras_and_the_field_in_headless_chromium(tiny_run, tmp_path):
    pytest.importorskip("viser", reason="viser is not installed (pip install 'nerflab[view]')")
    if chromium_path() is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    from PIL import Image

    from pipeline.viewer.server import ViewerConfig, open_run_viewer

    v = open_run_viewer(tiny_run, cfg=ViewerConfig(port=0, moving_side=32, refine_sides=(64,)))
    try:
        n_train = len(
            json.loads(
                (
                    Path(json.loads((tiny_run / "meta.json").read_text())["data_dir"])
                    / "transforms.json"
                ).read_text()
            )["train_filenames"]
        )
        # the camera list is complete: one frustum per training camera, all named in the list
        assert len(v.frusta) == n_train == len(v.scene.names)
        assert list(v.camera_list.options)[1:] == v.scene.names
        shot = tmp_path / "viewer.png"
        info = screenshot(v.url, shot, tmp_path / "chromium", ready=lambda: v.stats.frames >= 2)
        assert (
            v.stats.frames >= 2 and v.stats.last_side == 64
        )  # refined after the first frame at 32 px
        assert info["canvases"] and max(w * h for w, h in info["canvases"]) > 100 * 100
        img = np.asarray(Image.open(io.BytesIO(shot.read_bytes())).convert("RGB"), np.float64)
        # not blank: the page holds many colours with a real spread (a blank canvas is one colour)
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50
    finally:
        v.stop()


def test_training_feed_hands_the_viewer_copies_of_the_live_model(tiny_sphere, tmp_path):
    pytest.importorskip("viser", reason="viser is not installed (pip install 'nerflab[view]')")
    from pipeline.viewer.server import FieldViewer, TrainingFeed, ViewerConfig, scene_from_dataset

    scene = scene_from_dataset(tiny_sphere, TINY_FAST.data)
    v = FieldViewer(scene, None, TINY_FAST.train.chunk_rays, None, ViewerConfig(port=0))
    try:
        feed = TrainingFeed(v, every_s=0.0)
        seen = []
        r = train(
            C.replace(TINY_FAST, train={"iters": 6}),
            tiny_sphere,
            tmp_path / "run",
            on_step=lambda step, model: (feed(step, model), seen.append(model)),
        )
        assert feed.copies == r.steps == 6 and v.step == 6 and v.model_version == 6
        assert v._model is not seen[-1]  # a copy, never the model being trained
        assert not any(p.requires_grad for p in v._model.parameters())
    finally:
        v.stop()


def test_train_view_cli_feeds_the_viewer_and_then_shows_the_final_weights(
    tiny_sphere, tmp_path, monkeypatch
):
    pytest.importorskip("viser", reason="viser is not installed (pip install 'nerflab[view]')")
    import pipeline.commands.train as train_cmd
    from pipeline.commands.main import main

    served = {}

    def serve_once(v, what):  # instead of waiting for Ctrl-C
        served.update(step=v.step, version=v.model_version, frusta=len(v.frusta), what=what)
        v.stop()
        return 0

    monkeypatch.setattr(train_cmd, "serve_forever", serve_once)
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                str(tiny_sphere),
                "--out",
                str(run),
                "--preset",
                "fast",
                "--iters",
                "3",
                "--batch-rays",
                "64",
                "--val-every",
                "0",
                "--view",
                "--port",
                "0",
                "-q",
            ]
        )
        == 0
    )
    # at least the first step's copy (the feed copies at most every 2 s),
    # then the final checkpoint's model
    assert served["version"] >= 2 and served["step"] == 3 and served["what"] == str(run)
    assert served["frusta"] == len(
        json.loads((tiny_sphere / "transforms.json").read_text())["train_filenames"]
    )
