"""Fixtures of the reliability tests: real second processes that hold a lock or die mid-write, and
a tiny trained run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from nerf import config as C
from tests.helpers import tiny_mlp

ROOT = Path(__file__).resolve().parents[2]


class Child:
    """A second Python process running ``script``; it prints one line when it reached its point."""

    def __init__(self, script: str, *args: str):
        env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", script, *map(str, args)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.pid = self.proc.pid

    def ready(self) -> str:
        """The child's first line of output (it has reached the point the test waits for)."""
        line = self.proc.stdout.readline().strip()
        assert line, f"child {self.pid} exited before it was ready: {self.proc.stderr.read()}"
        return line

    def kill9(self) -> None:
        """``kill -9``: no finally block, no atexit handler runs."""
        os.kill(self.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def finish(self) -> int:
        _, err = self.proc.communicate(timeout=30)
        assert self.proc.returncode == 0, err
        return self.proc.returncode


@pytest.fixture
def child():
    """``child(script, *args)`` starts a :class:`Child`;
    every one still running is killed at the end."""
    started: list[Child] = []

    def start(script: str, *args) -> Child:
        c = Child(script, *args)
        started.append(c)
        return c

    yield start
    for c in started:
        if c.proc.poll() is None:
            c.proc.kill()
        c.proc.wait(timeout=10)
        c.proc.stdout.close()
        c.proc.stderr.close()


@pytest.fixture
def dead_pid() -> int:
    """The pid of a process that has exited (on this host)."""
    p = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(p.stdout)


@pytest.fixture
def read_only_dir(tmp_path):
    """A 0o555 directory; skips where this user writes into it anyway
    (root with CAP_DAC_OVERRIDE)."""
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    try:
        (ro / "probe").touch()
    except PermissionError:
        yield ro
    else:
        (ro / "probe").unlink()
        pytest.skip(
            "this user writes into a 0o555 directory anyway (root): permissions cannot be tested"
        )
    finally:
        ro.chmod(0o755)


@pytest.fixture
def lock_files_denied(monkeypatch):
    """Creating any ``*.lock`` file fails with EACCES (an unwritable place, even for root)."""
    real_open = os.open

    def denied(path, *a, **k):
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", denied)


# a 2-step MLP run: seconds on a CPU
TWO_STEPS = C.replace(
    tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
    train={"iters": 2, "batch_rays": 64, "ckpt_every": 0},
)


@pytest.fixture(scope="module")
def run(tiny_sphere, tmp_path_factory):
    """A 2-step run on the session's sphere dataset (32x32, 8 views)."""
    from nerf.trainer import train

    out = tmp_path_factory.mktemp("runs") / "run"
    train(TWO_STEPS, tiny_sphere, out)
    return out
