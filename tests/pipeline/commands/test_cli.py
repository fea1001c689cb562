"""The nerflab CLI: sub-commands, the global -v flag, and one way of reporting user errors."""

from __future__ import annotations

import argparse

import pytest

from nerf.config import get_preset
from nerf.engine.rundir import RunDirError
from nerf.engine.step import NonFiniteError
from pipeline.commands import main as cli
from pipeline.core.errors import ConfigError, DatasetError, NerflabError
from pipeline.core.imageio import ImageError, read_image_linear
from pipeline.core.metrics import MetricError
from pipeline.eval.evaluation import EvalError
from pipeline.pose import PoseError
from pipeline.studies.ablation_study import AblationError
from synth.scene import SceneError


@pytest.mark.parametrize("command", [c[0] for c in cli.COMMANDS])
def test_verbose_flag_works_before_every_subcommand(command, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["-v", command, "--help"])
    assert e.value.code == 0
    assert f"nerflab {command}" in capsys.readouterr().out


@pytest.mark.parametrize(
    "cls",
    [
        SceneError,
        DatasetError,
        RunDirError,
        NonFiniteError,
        PoseError,
        EvalError,
        MetricError,
        AblationError,
        ConfigError,
        ImageError,
    ],
)
def test_every_user_error_derives_from_the_one_base(cls):
    assert issubclass(cls, NerflabError)


def _parser_with(func) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nerflab")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")
    sub.add_parser("boom").set_defaults(func=func)
    return p


def test_a_user_error_is_one_line_and_exit_2(monkeypatch, capsys):
    def fails(_):
        raise DatasetError("/data/x/transforms.json: frame 3 has no file_path")

    monkeypatch.setattr(cli, "build_parser", lambda: _parser_with(fails))
    assert cli.main(["boom"]) == 2
    err = capsys.readouterr().err
    assert err == "nerflab boom: error: /data/x/transforms.json: frame 3 has no file_path\n"


def test_a_bug_keeps_its_traceback(monkeypatch):
    def buggy(_):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(cli, "build_parser", lambda: _parser_with(buggy))
    with pytest.raises(ZeroDivisionError):
        cli.main(["boom"])


def test_library_errors_name_the_problem_not_a_flag(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        get_preset("nope")
    with pytest.raises(ImageError, match="missing.png: image not found"):
        read_image_linear(tmp_path / "missing.png")


def test_train_on_a_missing_dataset_exits_2_and_names_it(tmp_path, capsys):
    assert (
        cli.main(
            [
                "train",
                str(tmp_path / "nowhere"),
                "--out",
                str(tmp_path / "run"),
                "--iters",
                "1",
                "-q",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("nerflab train: error: ") and "nowhere" in err


def test_run_plans_a_users_capture(tmp_path):
    """``nerflab run --images`` / ``--video`` / the capture scene: the steps,
    their inputs and the truth."""
    from pipeline.orchestrate import runner as r

    images = tmp_path / "phone" / "images"
    images.mkdir(parents=True)
    (tmp_path / "phone" / "truth").mkdir()
    (tmp_path / "phone" / "truth" / "transforms.json").write_text("{}")
    assert r.capture_truth(images, None) == tmp_path / "phone" / "truth"  # found beside images/
    assert r.capture_truth(tmp_path / "phone", None) == tmp_path / "phone" / "truth"
    assert r.capture_truth(tmp_path / "elsewhere", None) is None
    steps = r.capture_plan(images, "images", "fast", tmp_path / "out", 0, None)
    assert [s[0] for s in steps] == ["pose", "train", "eval"]
    assert steps[0][2][:2] == ["pose", str(images)] and "--truth" not in steps[0][2]
    video = r.capture_plan(
        tmp_path / "walk.mp4", "video", "fast", tmp_path / "out", 30, tmp_path / "t"
    )
    assert [s[0] for s in video] == ["frames", "pose", "train", "eval"]
    assert video[0][2][-3:] == ["--frames", "30", "-q"] and video[1][2][1] == str(
        tmp_path / "out" / "frames"
    )
    assert video[1][2][-2:] == ["--truth", str(tmp_path / "t")]
    cap = r.plan("capture", "fast", "colmap", tmp_path / "c", 64, 8, 4)
    assert [s[0] for s in cap] == ["synth", "pose", "train", "eval"]
    assert cap[0][1] == tmp_path / "c" / "data" / "truth" / "meta.json"
    assert cap[1][2][1] == str(tmp_path / "c" / "data" / "images")
    assert r.run_capture(images=None, video=None) == 2
    assert r.run_capture(video=tmp_path / "missing.mp4", out=tmp_path / "o") == 2
