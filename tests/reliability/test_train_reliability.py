"""``nerflab train`` / ``render`` and the run directory under faults: a second writer, damaged
checkpoints, runs of no steps, an ``--out`` that is a file or cannot be written, a run that fails
before its first checkpoint, a single training view. Each refusal: exit 2, a message naming the file
and the problem, nothing that looks like a run left behind."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys

import pytest
import torch

from nerf import config as C
from nerf import trainer as trainer_mod
from nerf.engine import rundir
from nerf.engine.step import NonFiniteError
from nerf.trainer import EmptyRunError, train
from pipeline.commands.main import main
from pipeline.core.errors import EXIT_USER_ERROR, ConfigError
from pipeline.core.fsutil import directory_lock, host_tag
from tests.helpers import tiny_mlp
from tests.reliability.conftest import ROOT

TINY = C.replace(
    tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
    train={"iters": 6, "batch_rays": 64, "ckpt_every": 3, "log_every": 1},
)
TRAIN_ARGS = [
    "--preset",
    "paper-small",
    "--iters",
    "2",
    "--batch-rays",
    "32",
    "--n-coarse",
    "4",
    "--n-fine",
    "4",
    "--val-every",
    "0",
    "-q",
]
RUN_FILES = ("config.json", "meta.json", "metrics.jsonl", "checkpoints")


@pytest.fixture(scope="module")
def trained(tiny_sphere, tmp_path_factory):
    """A finished TINY run (checkpoints step 3, step 6, final at 6); copy it before damaging it."""
    run = tmp_path_factory.mktemp("runs") / "run"
    train(TINY, tiny_sphere, run)
    return run


@pytest.fixture
def run_copy(trained, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(trained, dst)
    return dst


def damage(path, how: str) -> None:
    if how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(b"\x00garbage, not a torch file\n" * 10)


def looks_like_no_run(d) -> bool:
    return not d.exists() or not any((d / n).exists() for n in RUN_FILES)


# --- 1. one writer per run directory --------------------------------------------------------------


def test_a_second_train_of_the_same_run_dir_is_refused_naming_the_holder(tiny_sphere, tmp_path):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    with directory_lock(run, "training run"):  # held by this process: the CLI below is a second one
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "pipeline.commands",
                "train",
                str(tiny_sphere),
                "--out",
                str(run),
                *TRAIN_ARGS,
            ],
            check=False,
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert p.returncode == EXIT_USER_ERROR, p.stderr
    assert (
        f"error: {run}: another process is writing this training run: pid {os.getpid()} on host"
        in p.stderr
    )
    assert "Traceback" not in p.stderr
    assert not run.exists()  # nothing written by the refused writer


def test_a_render_into_a_locked_output_is_refused(trained, tmp_path, capsys):
    out = tmp_path / "render"
    with directory_lock(out, "render output"):
        assert (
            main(["render", str(trained), "--out", str(out), "--limit", "1", "-q"])
            == EXIT_USER_ERROR
        )
    assert (
        f"{out}: another process is writing this render output: pid {os.getpid()}"
        in capsys.readouterr().err
    )
    assert not out.exists()


# --- 2. damaged checkpoints -----------------------------------------------------------------------


@pytest.mark.parametrize("how", ["truncated", "empty", "garbage"])
def test_a_damaged_final_checkpoint_falls_back_to_the_last_valid_one(
    run_copy, tmp_path, caplog, how
):
    final = run_copy / "checkpoints" / "final.pt"
    damage(final, how)
    with caplog.at_level(logging.WARNING, logger="nerf.engine.rundir"):
        _, _, ckpt, _ = rundir.load_run(run_copy, device=torch.device("cpu"))
    assert ckpt["step"] == 6  # step_0000006.pt
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(str(final) in w and "damaged checkpoint" in w and "skipped" in w for w in warned), (
        warned
    )
    # render and --resume go on from it; resuming writes a valid final.pt again
    assert main(["render", str(run_copy), "--out", str(tmp_path / "r"), "--limit", "1", "-q"]) == 0
    assert json.loads((tmp_path / "r" / "render.json").read_text())["checkpoint_step"] == 6
    res = train(
        TINY, json.loads((run_copy / "meta.json").read_text())["data_dir"], run_copy, resume=True
    )
    assert res.steps == 6 and rundir.load_checkpoint(final)["step"] == 6


def test_damaged_newer_checkpoints_are_skipped_down_to_a_valid_one(run_copy, caplog):
    ck = run_copy / "checkpoints"
    damage(ck / "final.pt", "truncated")
    damage(ck / "step_0000006.pt", "empty")
    with caplog.at_level(logging.WARNING, logger="nerf.engine.rundir"):
        assert rundir.latest_checkpoint(run_copy) == ck / "step_0000003.pt"
    text = caplog.text
    assert (
        "final.pt: damaged checkpoint" in text
        and "step_0000006.pt: damaged checkpoint (0 bytes" in text
    )


def test_no_valid_checkpoint_is_an_error_naming_the_run_and_every_damaged_file(
    run_copy, tmp_path, capsys
):
    ck = run_copy / "checkpoints"
    for name, how in (
        ("final.pt", "garbage"),
        ("step_0000006.pt", "truncated"),
        ("step_0000003.pt", "empty"),
    ):
        damage(ck / name, how)
    with pytest.raises(rundir.RunDirError) as e:
        rundir.latest_checkpoint(run_copy)
    msg = str(e.value)
    assert msg.startswith(f"{run_copy}: no valid checkpoint; damaged: ")
    for name in ("final.pt", "step_0000006.pt", "step_0000003.pt"):
        assert str(ck / name) in msg
    assert main(["render", str(run_copy), "--out", str(tmp_path / "r"), "-q"]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert "no valid checkpoint" in err and "Traceback" not in err and not (tmp_path / "r").exists()


def test_a_checkpoint_without_the_expected_keys_is_damaged(tmp_path):
    path = rundir.checkpoint_dir(tmp_path) / "final.pt"
    path.parent.mkdir()
    torch.save({"step": 3}, path)  # unpickles, but holds no model
    with pytest.raises(
        rundir.CheckpointError,
        match=r"final.pt: damaged checkpoint \(missing \['model', 'scene'\]\)",
    ):
        rundir.load_checkpoint(path)


def test_half_written_checkpoints_of_dead_writers_are_removed(tiny_sphere, tmp_path, dead_pid):
    ck = tmp_path / "run" / "checkpoints"
    ck.mkdir(parents=True)
    dead = ck / f".step_0000009.pt.{dead_pid}-{host_tag()}.abcd1234.tmp"  # a writer killed mid-save
    live = (
        ck / f".step_0000012.pt.1-{host_tag()}.abcd1234.tmp"
    )  # pid 1 lives: its writer may be saving now
    for p in (dead, live):
        p.write_bytes(b"half a checkpoint")
    train(TINY, tiny_sphere, tmp_path / "run")
    assert not dead.exists() and live.exists()
    assert rundir.latest_checkpoint(tmp_path / "run").name == "final.pt"


# --- 3. runs of no steps --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flag, value, says",
    [
        ("--iters", "0", "must be a positive integer (1 or more), got 0"),
        ("--iters", "-5", "must be a positive integer (1 or more), got -5"),
        ("--minutes", "-1", "must be a positive number (more than 0), got -1"),
        ("--minutes", "0", "must be a positive number (more than 0), got 0"),
        ("--batch-rays", "0", "must be a positive integer (1 or more), got 0"),
        ("--downscale", "3", "choose auto or one of (1, 2, 4, 8, 16), not '3'"),
    ],
)
def test_train_flags_that_make_an_empty_run_are_refused(
    tiny_sphere, tmp_path, capsys, flag, value, says
):
    with pytest.raises(SystemExit) as e:
        main(
            ["train", str(tiny_sphere), "--out", str(tmp_path / "run"), *TRAIN_ARGS, flag, value]
        )  # the last wins
    assert e.value.code == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"argument {flag}: {says}" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "train_changes, says",
    [
        ({"iters": 0}, "train.iters must be 1 or more"),
        ({"iters": -5}, "train.iters must be 1 or more"),
        ({"minutes": 0.0}, "train.minutes must be more than 0"),
        ({"minutes": -1.0}, "train.minutes must be more than 0"),
        (
            {"batch_rays": 0},
            "train.batch_rays must be 1 or more: the batch size is 0 rays per step",
        ),
    ],
)
def test_the_library_refuses_configs_of_no_steps_before_writing(
    tiny_sphere, tmp_path, train_changes, says
):
    with pytest.raises(ConfigError, match=says) as e:
        train(C.replace(TINY, train=train_changes), tiny_sphere, tmp_path / "run")
    assert "NaN" not in str(e.value) and "pixels" not in str(
        e.value
    )  # the batch size, not the data
    assert list(tmp_path.iterdir()) == []


def test_a_run_that_ends_after_0_steps_is_not_complete(tiny_sphere, tmp_path):
    with pytest.raises(EmptyRunError, match="ended after 0 training steps"):
        train(
            C.replace(TINY, train={"minutes": 1e-12}), tiny_sphere, tmp_path / "run"
        )  # over before step 1
    assert looks_like_no_run(tmp_path / "run")


def test_an_empty_batch_names_the_batch_size_not_the_pixels(tiny_sphere):
    model = trainer_mod.build_model(
        TINY, trainer_mod.load_dataset(tiny_sphere, TINY.data, splits=("train",))
    )
    opt = torch.optim.Adam(model.parameters())
    empty = torch.zeros(0, 3)
    with pytest.raises(ConfigError, match="batch holds 0 rays"):
        trainer_mod.train_step(
            model, opt, trainer_mod.RayBatch(empty, empty), empty, torch.Generator(), 1e-3, None
        )


# --- 4. --out a file, or in a place that cannot be written ----------------------------------------


@pytest.mark.parametrize("command", ["train", "render"])
def test_out_naming_a_file_is_refused(trained, tiny_sphere, tmp_path, capsys, command):
    f = tmp_path / "out"
    f.write_text("keep me")
    src = tiny_sphere if command == "train" else trained
    extra = TRAIN_ARGS if command == "train" else ["-q"]
    assert main([command, str(src), "--out", str(f), *extra]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {f}: exists and is not a directory" in err and "Traceback" not in err
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize("command", ["train", "render"])
def test_out_where_nothing_can_be_written_is_refused(
    trained, tiny_sphere, tmp_path, capsys, monkeypatch, command
):
    real_open = os.open

    def denied(
        path, *a, **k
    ):  # what a 0o555 parent does to a non-root user (tests may run as root)
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", denied)
    src = tiny_sphere if command == "train" else trained
    extra = TRAIN_ARGS if command == "train" else ["-q"]
    assert main([command, str(src), "--out", str(tmp_path / "out"), *extra]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert (
        f"error: {tmp_path / 'out'}: cannot create its lock file" in err
        and "Permission denied" in err
    )
    assert list(tmp_path.iterdir()) == []


def test_out_in_a_read_only_directory_is_refused_for_real(tiny_sphere, read_only_dir, capsys):
    assert (
        main(["train", str(tiny_sphere), "--out", str(read_only_dir / "run"), *TRAIN_ARGS])
        == EXIT_USER_ERROR
    )
    assert "Permission denied" in capsys.readouterr().err


# --- 5. a run that fails before its first checkpoint ----------------------------------------------


def _fails_at_first_step(*a, **k):
    raise NonFiniteError("loss is nan (non-finite); the step was not applied")


def test_a_run_that_fails_in_its_first_steps_leaves_no_run_behind(
    tiny_sphere, tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(
        trainer_mod, "train_step", _fails_at_first_step
    )  # after config.json and meta.json
    run = tmp_path / "run"
    assert main(["train", str(tiny_sphere), "--out", str(run), *TRAIN_ARGS]) == EXIT_USER_ERROR
    assert "loss is nan" in capsys.readouterr().err
    assert not run.exists() and list(tmp_path.iterdir()) == []
    # into a directory that existed: it stays, emptied of what the run wrote; others' files are kept
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    with pytest.raises(NonFiniteError):
        train(TINY, tiny_sphere, run)
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


def test_a_run_that_fails_after_a_checkpoint_stays_resumable(tiny_sphere, tmp_path):
    def stop(step, total, res, elapsed):
        if step == 4:
            raise KeyboardInterrupt  # Ctrl-C after step_0000003.pt

    with pytest.raises(KeyboardInterrupt):
        train(TINY, tiny_sphere, tmp_path / "run", progress=stop)
    assert all((tmp_path / "run" / n).exists() for n in RUN_FILES)
    assert train(TINY, tiny_sphere, tmp_path / "run", resume=True).steps == 6


def test_a_failed_resume_removes_nothing(run_copy, tiny_sphere, monkeypatch):
    before = sorted(p.relative_to(run_copy) for p in run_copy.rglob("*"))
    monkeypatch.setattr(trainer_mod, "train_step", _fails_at_first_step)
    with pytest.raises(NonFiniteError):
        train(C.replace(TINY, train={"iters": 9}), tiny_sphere, run_copy, resume=True)
    assert sorted(p.relative_to(run_copy) for p in run_copy.rglob("*")) == before


# --- 9. a single training view --------------------------------------------------------------------


def test_a_single_training_view_is_a_warning_not_an_error(tiny_sphere, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="nerf.trainer"):
        res = train(
            C.replace(TINY, train={"iters": 1}, data={"n_train_images": 1}),
            tiny_sphere,
            tmp_path / "run",
        )
    assert res.steps == 1
    warned = [
        r.getMessage()
        for r in caplog.records
        if r.levelno == logging.WARNING and r.name == "nerf.trainer"
    ]
    assert (
        len(warned) == 1
        and "a single training view" in warned[0]
        and "cannot constrain the geometry" in warned[0]
    )
