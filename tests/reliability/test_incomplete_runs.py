"""An incomplete run is used by nothing (issue 30, item 4): after an interrupted ``--resume``,
meta.json says incomplete while the final.pt of the shorter run before it remains; render, export
and eval refuse it the same way, and ``nerflab run`` resumes it instead of skipping its training.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nerf import config as C
from nerf.engine.rundir import RunDirError, final_checkpoint
from nerf.inference import open_run
from nerf.trainer import train
from pipeline.commands.main import main
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.orchestrate import runner as R
from tests.helpers import TINY_FAST, Killed, kill_at


@pytest.fixture(scope="module")
def resume_killed(tiny_sphere, tmp_path_factory) -> Path:
    """A complete 20-step run, then ``--resume`` to 30 steps killed at step 25."""
    run = tmp_path_factory.mktemp("runs") / "run"
    train(TINY_FAST, tiny_sphere, run)
    longer = C.replace(TINY_FAST, train={"iters": 30, "ckpt_every": 5})
    with pytest.raises(Killed):
        train(longer, tiny_sphere, run, resume=True, progress=kill_at(25))
    return run


def test_the_interrupted_resume_leaves_an_older_final_checkpoint(resume_killed):
    meta = json.loads((resume_killed / "meta.json").read_text())
    assert meta["complete"] is False and final_checkpoint(resume_killed).is_file()


def test_open_run_refuses_it_unless_a_checkpoint_is_named(resume_killed):
    with pytest.raises(RunDirError, match="the training run is incomplete.*resume it"):
        open_run(resume_killed)
    assert open_run(resume_killed, final_checkpoint(resume_killed)).checkpoint["step"] == 20


@pytest.mark.parametrize(
    "argv",
    [
        ["render", "{run}", "--out", "{tmp}/render", "--limit", "1", "-q"],
        ["export", "{run}", "--mesh", "{tmp}/mesh.ply", "--resolution", "16", "-q"],
        ["eval", "{run}", "--out", "{tmp}/eval", "--no-videos"],
    ],
    ids=["render", "export", "eval"],
)
def test_render_export_and_eval_refuse_it_and_write_nothing(resume_killed, tmp_path, capsys, argv):
    argv = [a.format(run=resume_killed, tmp=tmp_path) for a in argv]
    assert main(argv) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert err.startswith(f"nerflab {argv[0]}: error: ") and "incomplete" in err
    assert list(tmp_path.iterdir()) == []


def test_run_resumes_its_training_instead_of_skipping_it(resume_killed):
    step = R.Step(
        "train",
        resume_killed / "meta.json",
        ["train", "DATA", "--out", str(resume_killed)],
        resume_killed,
        hands_on=(final_checkpoint(resume_killed),),
    )
    assert not R.step_complete(step)  # final.pt exists; the run is not complete
    assert R.check_step(step, None).state == "to run"  # no record: made by no other inputs
    assert R.attempt_args(step, redo=False)[-1] == "--resume"
