"""Ctrl-C (SIGINT) and SIGTERM: one line, exit 130 / 143, no traceback. Training finishes the step
under way, saves its checkpoint and releases its lock, so ``--resume`` loses nothing (it ends with
the weights of an uninterrupted run); render, eval and export keep nothing half-written."""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch

from nerf import config as C
from nerf import trainer as trainer_mod
from nerf.engine import rundir
from nerf.trainer import train
from pipeline.commands.main import main
from tests.helpers import tiny_mlp

TRAIN_ARGS = ["--preset", "paper-small", "--iters", "6", "--batch-rays", "32", "--n-coarse", "4"]
TRAIN_ARGS += ["--n-fine", "4", "--val-every", "0", "--ckpt-every", "0", "--threads", "1", "-q"]
TINY = C.replace(
    tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
    train={"iters": 2, "batch_rays": 64, "ckpt_every": 0},
)


def _train(data, out, *extra) -> int:
    return main(["train", str(data), "--out", str(out), *TRAIN_ARGS, *extra])


def _weights(run) -> dict:
    return torch.load(run / "checkpoints" / "final.pt", weights_only=False)["model"]


@pytest.fixture
def signal_in_step(monkeypatch):
    """``signal_in_step(signum, at)``: the process receives ``signum`` in the middle of step
    ``at`` (before its optimiser update), as a Ctrl-C or a ``kill`` would."""

    def arm(signum: int, at: int) -> None:
        real = trainer_mod.train_step
        calls = []

        def step(*a, **k):
            calls.append(1)
            if len(calls) == at:
                os.kill(os.getpid(), signum)
            return real(*a, **k)

        monkeypatch.setattr(trainer_mod, "train_step", step)

    return arm


def test_ctrl_c_saves_the_step_and_resume_ends_where_an_uninterrupted_run_ends(
    tiny_sphere, tmp_path, capsys, signal_in_step, monkeypatch
):
    assert _train(tiny_sphere, tmp_path / "full") == 0
    signal_in_step(signal.SIGINT, 3)
    run = tmp_path / "run"
    assert _train(tiny_sphere, run) == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nerflab train: interrupted by SIGINT:")
    assert "stopped at step 3 of 6; checkpoint step_0000003.pt holds it" in lines[0]
    assert rundir.load_checkpoint(run / "checkpoints" / "step_0000003.pt")["step"] == 3
    assert not (tmp_path / ".run.lock").exists()  # the lock is released
    assert not rundir.read_meta(run)["complete"]
    monkeypatch.undo()
    assert _train(tiny_sphere, run, "--resume") == 0
    want, got = _weights(tmp_path / "full"), _weights(run)
    assert all(torch.equal(want[k], got[k]) for k in want)


def test_sigterm_saves_the_step_and_exits_143(tiny_sphere, tmp_path, capsys, signal_in_step):
    signal_in_step(signal.SIGTERM, 2)
    run = tmp_path / "run"
    assert _train(tiny_sphere, run) == 143
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nerflab train: interrupted by SIGTERM:")
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_0000002.pt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handlers restored


def test_a_second_ctrl_c_stops_at_once(tiny_sphere, tmp_path, monkeypatch):
    real = trainer_mod.train_step
    calls = []

    def step(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)  # the impatient user: no checkpoint is waited for
        return real(*a, **k)

    monkeypatch.setattr(trainer_mod, "train_step", step)
    with pytest.raises(KeyboardInterrupt):
        train(C.replace(TINY, train={"iters": 6}), tiny_sphere, tmp_path / "run")
    assert len(calls) == 2
    assert os.listdir(tmp_path) == []  # a new run without a checkpoint leaves nothing


@pytest.fixture(scope="module")
def trained(tiny_sphere, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "run"
    train(TINY, tiny_sphere, run)
    return run


def _ctrl_c(*a, **k):
    raise KeyboardInterrupt


@pytest.mark.parametrize(
    "where, argv",
    [
        (
            "nerf.export.images.render_frame",
            ["render", "RUN", "--out", "OUT", "--limit", "1", "-q"],
        ),
        ("pipeline.eval.evaluation.write_views", ["eval", "RUN", "--out", "OUT", "--limit", "1"]),
        ("pipeline.commands.export.export_mesh", ["export", "RUN", "--mesh", "OUT.ply", "-q"]),
    ],
)
def test_render_eval_and_export_stop_with_one_line(
    trained, tmp_path, capsys, monkeypatch, where, argv
):
    monkeypatch.setattr(where, _ctrl_c)
    out = tmp_path / "out"
    words = [str(trained) if w == "RUN" else w.replace("OUT", str(out)) for w in argv]
    assert main(words) == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"nerflab {argv[0]}: interrupted by SIGINT: unfinished outputs were not kept"]
    assert os.listdir(tmp_path) == []  # no output, no staging, no lock


def test_ctrl_c_from_outside_a_training_process(tiny_sphere, tmp_path, child):
    """A real second process, interrupted by its parent at a moment it does not choose."""
    script = (
        "import sys\n"
        "from nerf import trainer\n"
        "from pipeline.commands.main import main\n"
        "real = trainer.advance\n"
        "def advance(run):\n"
        "    r = real(run)\n"
        "    if run.step == 2: print('ready', flush=True)\n"
        "    return r\n"
        "trainer.advance = advance\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    run = tmp_path / "run"
    args = [a if a != "6" else "100000" for a in TRAIN_ARGS]
    c = child(script, "train", str(tiny_sphere), "--out", str(run), *args)
    assert c.ready() == "ready"
    time.sleep(0.2)
    c.proc.send_signal(signal.SIGINT)
    _, err = c.proc.communicate(timeout=60)
    assert c.proc.returncode == 130, err
    assert "Traceback" not in err
    assert "nerflab train: interrupted by SIGINT:" in err.strip().splitlines()[-1]
    (ckpt,) = (run / "checkpoints").glob("step_*.pt")
    assert rundir.load_checkpoint(ckpt)["step"] >= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
