"""A full disk (ENOSPC) while training or rendering: exit 2 with a message that says the disk is
full and where, no traceback, and nothing half-written left to be trusted (the checkpoints before
stay valid, a new run that never checkpointed leaves nothing that looks like a run)."""

from __future__ import annotations

import errno
import os

import pytest
import torch

from nerf import config as C
from nerf.engine import rundir
from nerf.export import images
from nerf.trainer import train
from pipeline.commands.main import main
from pipeline.core.fsutil import DiskFullError
from tests.helpers import tiny_mlp

TINY = C.replace(
    tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
    train={"iters": 2, "batch_rays": 64, "ckpt_every": 1},
)
TRAIN_ARGS = ["--preset", "paper-small", "--iters", "2", "--batch-rays", "32", "--n-coarse", "4"]
TRAIN_ARGS += ["--n-fine", "4", "--val-every", "0", "--ckpt-every", "1", "--threads", "1", "-q"]


@pytest.fixture
def full_disk_after(monkeypatch):
    """``full_disk_after(n)``: the first ``n`` checkpoints are written, then every ``torch.save``
    writes to a full disk (``/dev/full``: the kernel's own ENOSPC)."""
    real_save = torch.save

    def arm(n: int) -> None:
        calls = []

        def save(obj, f, *a, **k):
            calls.append(1)
            if len(calls) <= n:
                return real_save(obj, f, *a, **k)
            if isinstance(f, (str, os.PathLike)):
                return real_save(obj, "/dev/full", *a, **k)
            with open("/dev/full", "wb") as full:
                return real_save(obj, full, *a, **k)

        monkeypatch.setattr(torch, "save", save)

    return arm


def test_a_full_disk_at_a_checkpoint_names_it_and_keeps_the_earlier_ones(
    tiny_sphere, tmp_path, full_disk_after
):
    full_disk_after(1)
    run = tmp_path / "run"
    with pytest.raises(DiskFullError, match="the disk is full") as e:
        train(TINY, tiny_sphere, run)
    assert "step_0000002.pt" in str(e.value) and "MB free" in str(e.value)
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert ckpts == ["step_0000001.pt"]  # no temporary left, the earlier one kept
    assert rundir.load_checkpoint(run / "checkpoints" / ckpts[0])["step"] == 1
    assert not rundir.read_meta(run)["complete"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # the lock is released


def test_the_cli_says_the_disk_is_full_and_leaves_no_run(
    tiny_sphere, tmp_path, capsys, full_disk_after
):
    full_disk_after(0)
    run = tmp_path / "run"
    assert main(["train", str(tiny_sphere), "--out", str(run), *TRAIN_ARGS]) == 2
    err = capsys.readouterr().err
    assert "nerflab train: error: checkpoint not written:" in err
    assert "the disk is full (No space left on device" in err and "Traceback" not in err
    assert os.listdir(tmp_path) == []  # a new run that never checkpointed leaves nothing


@pytest.fixture(scope="module")
def trained(tiny_sphere, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "run"
    train(C.replace(TINY, train={"ckpt_every": 0}), tiny_sphere, run)
    return run


def test_a_full_disk_during_render_is_an_error_naming_the_output(
    trained, tmp_path, capsys, monkeypatch
):
    def png_on_full_disk(path, image):
        with open(path, "wb") as f:
            f.write(b"\x89PNG half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(images.imageio, "write_png", png_on_full_disk)
    out = tmp_path / "renders"
    assert main(["render", str(trained), "--out", str(out), "--limit", "1", "-q"]) == 2
    err = capsys.readouterr().err
    assert f"nerflab render: error: {out}: the disk is full" in err and "MB free" in err
    assert "Traceback" not in err
    assert os.listdir(tmp_path) == []  # no half-written render, no staging, no lock
