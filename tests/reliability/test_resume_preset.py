"""``--resume`` continues the run's own config.json: a ``--preset`` other than the run's would be
silently ignored, so it is refused, naming both; the run is left as it was."""

from __future__ import annotations

import pytest

from pipeline.commands.main import main

TRAIN_ARGS = ["--iters", "1", "--batch-rays", "32", "--n-coarse", "4", "--n-fine", "4"]
TRAIN_ARGS += ["--val-every", "0", "--threads", "1", "-q"]


@pytest.fixture
def run(tiny_sphere, tmp_path):
    out = tmp_path / "run"
    assert (
        main(["train", str(tiny_sphere), "--out", str(out), "--preset", "paper-small", *TRAIN_ARGS])
        == 0
    )
    return out


def _files(run):
    return {p.relative_to(run): p.stat().st_mtime_ns for p in run.rglob("*")}


def test_resume_with_another_preset_is_refused_naming_both(tiny_sphere, run, capsys):
    before = _files(run)
    argv = ["train", str(tiny_sphere), "--out", str(run), "--resume", "--preset", "fast"]
    assert main([*argv, *TRAIN_ARGS]) == 2
    err = capsys.readouterr().err
    assert "nerflab train: error:" in err and "Traceback" not in err
    assert "trained with preset 'paper-small', not 'fast'" in err
    assert _files(run) == before


@pytest.mark.parametrize("preset", [[], ["--preset", "paper-small"]])
def test_resume_without_a_preset_or_with_the_runs_own_continues(tiny_sphere, run, preset):
    argv = ["train", str(tiny_sphere), "--out", str(run), "--resume", *preset, *TRAIN_ARGS]
    assert main([*argv, "--iters", "2"]) == 0  # the last --iters counts
