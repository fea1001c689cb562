"""A training step that cannot fit in memory is refused before anything is written
(with an override)."""

from __future__ import annotations

import pytest

from nerf import config as C
from nerf.engine import rundir
from nerf.engine.budget import check_step_memory, chunk_memory_bytes, step_memory_bytes
from nerf.export.images import render_run
from pipeline.commands.main import main as cli_main
from pipeline.core import machine
from pipeline.core.machine import ResourceError


def test_step_memory_grows_with_rays_and_samples():
    fast = C.get_preset("fast")
    base = step_memory_bytes(fast)
    four = C.replace(fast, train={"batch_rays": 4 * fast.train.batch_rays})
    assert step_memory_bytes(four) > 3 * (base - (256 << 20))
    assert step_memory_bytes(C.replace(fast, sampling={"march_steps": 768})) > base
    paper = C.get_preset("paper")
    assert 2 << 30 < step_memory_bytes(paper) < 8 << 30  # 1024 rays x 256 samples of an 8x256 MLP


def test_a_step_too_large_for_the_machine_is_refused_unless_allowed(monkeypatch):
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 4 << 30)
    huge = C.replace(C.get_preset("fast"), train={"batch_rays": 1 << 20})
    with pytest.raises(ResourceError, match=r"training step of 1048576 rays .* GiB available"):
        check_step_memory(huge)
    check_step_memory(C.replace(huge, train={"allow_large_memory": True}))  # logged, not refused
    check_step_memory(C.get_preset("fast"))


def test_the_cli_refuses_before_writing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 4 << 30)
    out = tmp_path / "run"
    rc = cli_main(
        [
            "train",
            str(tmp_path / "no-data-needed"),
            "--out",
            str(out),
            "--preset",
            "fast",
            "--batch-rays",
            str(1 << 20),
        ]
    )
    assert rc == 2 and "GiB available" in capsys.readouterr().err
    assert not out.exists()


def test_a_render_chunk_too_large_is_refused_before_the_weights_are_read(tmp_path, monkeypatch):
    fast = C.get_preset("fast")
    double = C.replace(fast, train={"chunk_rays": 2 * fast.train.chunk_rays})
    assert chunk_memory_bytes(double) > chunk_memory_bytes(fast)
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 1 << 30)
    run = tmp_path / "run"
    rundir.write_config(
        run, C.replace(fast, train={"chunk_rays": 1 << 18})
    )  # no checkpoint: never read
    with pytest.raises(ResourceError, match=r"rendering chunks of 262144 rays"):
        render_run(run, tmp_path / "out")
    assert not (tmp_path / "out").exists()
