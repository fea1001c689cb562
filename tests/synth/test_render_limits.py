"""The synth stage's bounds: the largest image the renderer can hold,
and the memory a view needs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.core import machine
from pipeline.core.machine import ResourceError
from synth import dataset as D
from synth.dataset import (
    MAX_RES,
    RENDER_BYTES_PER_PIXEL,
    RenderConfig,
    SceneError,
    check_render_memory,
    render_memory_bytes,
    synthesize,
)

ROOT = Path(__file__).resolve().parents[2]
GiB = 2**30


def test_memory_estimate_grows_with_pixels_not_samples():
    assert (
        render_memory_bytes(RenderConfig(res=16000, spp=1)) == 256 * 16000**2 + 1024 * 2**20
    )  # about 62.0 GiB
    assert render_memory_bytes(RenderConfig(res=512, spp=1)) == render_memory_bytes(
        RenderConfig(res=512, spp=1024)
    )


def test_the_largest_resolution_fits_32_bit_array_indices():
    assert MAX_RES**2 * 8 <= 2**32 < (MAX_RES + 1) ** 2 * 8
    RenderConfig(res=MAX_RES).validate()
    with pytest.raises(SceneError, match=f"res {MAX_RES + 1} makes images of"):
        RenderConfig(res=MAX_RES + 1).validate()


def test_a_render_too_large_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 4 * GiB)
    monkeypatch.setattr(
        D, "make_texture", lambda spec: np.full((4, 4, 3), 0.5, np.float32)
    )  # not 1 s of work
    with pytest.raises(
        ResourceError, match=r"^rendering 8192x8192 needs about 17\.0 GiB, 4\.0 GiB available"
    ):
        check_render_memory(RenderConfig(res=8192))
    check_render_memory(RenderConfig(res=8192), allow=True)  # allowed: a warning only
    with pytest.raises(ResourceError):
        synthesize("sphere", tmp_path / "out", RenderConfig(res=8192, views=1, spp=1))
    assert list(tmp_path.iterdir()) == []


PEAK = """
import json, sys, tempfile
from pathlib import Path
from synth.dataset import RenderConfig, prepare, render_dataset
from synth import mitsuba_render as mr
cfg = RenderConfig(res=int(sys.argv[1]), views=1, spp=4)
p = prepare("default", cfg)
mr.init_mitsuba()
def status_bytes(key):
    return int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1]) * 1024
base = status_bytes("VmRSS:")
with tempfile.TemporaryDirectory() as d:
    render_dataset(p, Path(d) / "out")
print(json.dumps({"base": base, "peak": status_bytes("VmHWM:")}))
"""
# VmHWM is this process's own high-water mark; getrusage's ru_maxrss also keeps the parent's
# resident size at fork/exec (Linux carries it over), so under a large pytest process it measured
# pytest, not the render.


@pytest.mark.slow
def test_the_estimate_bounds_the_measured_peak_memory():
    """Calibration check: one view at 1024x1024 stays below the estimate (measured:
    ~350 MiB over the base)."""
    res = 1024
    r = subprocess.run(
        [sys.executable, "-c", PEAK, str(res)],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    used = m["peak"] - m["base"]
    estimate = render_memory_bytes(RenderConfig(res=res))
    assert used < estimate, (used, estimate)
    assert used > 0.3 * (
        RENDER_BYTES_PER_PIXEL * res * res
    )  # the per-pixel term is not wildly off either
