"""``kill -9`` of a real training process at random moments (between steps, inside a checkpoint
write), then a rerun -- ``--resume`` when a checkpoint survived, a fresh start otherwise -- ends
with exactly the weights of an uninterrupted run, and no temporary is left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from synth.dataset import RenderConfig, synthesize

ROOT = Path(__file__).resolve().parents[2]
ARGS = [
    "--preset",
    "fast",
    "--iters",
    "150",
    "--ckpt-every",
    "10",
    "--val-every",
    "0",
    "--batch-rays",
    "256",
    "--threads",
    "1",
    "-q",
]


def _train(data: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.commands",
            "train",
            str(data),
            "--out",
            str(out),
            *ARGS,
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def _weights(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "final.pt", weights_only=False)["model"]


@pytest.mark.slow  # four short trainings in subprocesses: make test-slow
def test_train_killed_at_random_moments_reruns_to_the_uninterrupted_weights(tmp_path):
    data = tmp_path / "data"
    synthesize("default", data, RenderConfig(res=24, views=10, spp=4, seed=1))
    full = tmp_path / "full"
    assert _train(data, full).wait() == 0
    want = _weights(full)
    for k, delay in enumerate((2.0, 3.0, 4.0)):
        run = tmp_path / f"killed{k}"
        p = _train(data, run)
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        assert p.wait() == -signal.SIGKILL  # killed mid-run, not after it finished
        resume = (
            any((run / "checkpoints").glob("step_*.pt"))
            if (run / "checkpoints").is_dir()
            else False
        )
        rerun = _train(data, run, *(["--resume"] if resume else []))
        err = rerun.communicate()[1]
        assert rerun.returncode == 0, err
        got = _weights(run)
        assert got.keys() == want.keys()
        for name in want:
            assert torch.equal(got[name], want[name]), (delay, name)
        leftovers = [p.name for p in run.rglob("*") if p.name.endswith(".tmp") or ".tmp-" in p.name]
        assert leftovers == [], leftovers
