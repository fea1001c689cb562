"""``kill -9`` of a real pose or eval process half-way through (by the uninterrupted run's own
time), then a rerun: the same result as the uninterrupted run, and no staging directory or lock
left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nerf import config as C
from nerf.trainer import train
from synth.dataset import RenderConfig, synthesize

ROOT = Path(__file__).resolve().parents[2]


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.commands", *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def _timed(*args: str) -> tuple[int, float, str]:
    t0 = time.perf_counter()
    p = _start(*args)
    err = p.communicate()[1]
    return p.returncode, time.perf_counter() - t0, err


def _killed_then_rerun(tmp_path: Path, make_args, result) -> None:
    rc, seconds, err = _timed(*make_args(tmp_path / "full"))
    want = result(tmp_path / "full") if rc == 0 else None
    p = _start(*make_args(tmp_path / "killed"))
    time.sleep(0.5 * seconds)
    p.send_signal(signal.SIGKILL)
    p.wait()
    rc2, _, err2 = _timed(*make_args(tmp_path / "killed"))
    assert rc2 == rc, (err, err2)
    if rc == 0:
        assert result(tmp_path / "killed") == pytest.approx(
            want, rel=1e-6
        )  # threaded sums: not bit for bit
    left = [q.name for q in tmp_path.iterdir() if q.name.startswith(".killed")]
    assert left == [], left  # staging directories and the lock of the killed process are gone


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("k9")
    data = root / "data"
    synthesize("default", data, RenderConfig(res=96, views=24, spp=8, seed=3))
    run = root / "run"
    train(
        C.replace(C.get_preset("fast"), train={"iters": 30, "val_every": 0, "ckpt_every": 0}),
        data,
        run,
    )
    return data, run


@pytest.mark.slow  # pose runs COLMAP twice and a half: make test-slow
def test_pose_killed_half_way_reruns_to_the_same_poses(scene, tmp_path):
    data, _ = scene

    def poses(out: Path):
        t = json.loads((out / "transforms.json").read_text())
        return [f["transform_matrix"] for f in t["frames"]]

    _killed_then_rerun(tmp_path, lambda out: ["pose", str(data), "--out", str(out)], poses)


@pytest.mark.slow  # eval renders every test view twice and a half: make test-slow
def test_eval_killed_half_way_reruns_to_the_same_scores(scene, tmp_path):
    data, run = scene

    def scores(out: Path):
        s = json.loads((out / "metrics.json").read_text())["summary"]
        return s["psnr"], s["ssim"]

    _killed_then_rerun(
        tmp_path, lambda out: ["eval", str(run), "--out", str(out), "--data", str(data)], scores
    )
