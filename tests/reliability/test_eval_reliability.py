"""``nerflab eval`` under faults: a second writer, ``--out`` a file, ``--limit`` of no views, and
truth from another dataset than the run's (another scene, resolution or camera set). Each refusal:
exit 2, a message naming the problem, no report written."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from nerf.trainer import train
from pipeline.commands.main import main
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.core.fsutil import directory_lock
from synth.dataset import RenderConfig, synthesize
from tests.helpers import to_blender_layout
from tests.reliability.conftest import TWO_STEPS


@pytest.fixture(scope="module")
def others(tmp_path_factory):
    """Datasets the run was not trained on: another scene,
    and the same scene at another resolution."""
    root = tmp_path_factory.mktemp("others")
    synthesize("default", root / "scene", RenderConfig(res=32, views=8, spp=4, seed=0))
    synthesize("sphere", root / "res16", RenderConfig(res=16, views=8, spp=4, seed=0))
    return root


def eval_args(run, out, *extra):
    return ["eval", str(run), "--out", str(out), *extra]


@pytest.mark.parametrize("limit", ["0", "-1"])
def test_a_limit_of_no_views_is_refused(run, tmp_path, capsys, limit):
    with pytest.raises(SystemExit) as e:
        main(eval_args(run, tmp_path / "eval", "--limit", limit))
    assert e.value.code == EXIT_USER_ERROR
    assert (
        f"argument --limit: must be a positive integer (1 or more), got {limit}"
        in capsys.readouterr().err
    )
    assert list(tmp_path.iterdir()) == []


def test_an_eval_into_a_locked_output_is_refused(run, tmp_path, capsys):
    out = tmp_path / "eval"
    with directory_lock(out, "eval report"):
        assert main(eval_args(run, out)) == EXIT_USER_ERROR
    assert (
        f"{out}: another process is writing this eval report: pid {os.getpid()}"
        in capsys.readouterr().err
    )
    assert not out.exists()


def test_out_naming_a_file_is_refused(run, tmp_path, capsys):
    f = tmp_path / "eval"
    f.write_text("keep me")
    assert main(eval_args(run, f)) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {f}: exists and is not a directory" in err and "Traceback" not in err
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["eval"]


def test_out_where_nothing_can_be_written_is_refused(
    run, tmp_path, capsys, monkeypatch, lock_files_denied
):
    assert main(eval_args(run, tmp_path / "eval")) == EXIT_USER_ERROR
    assert f"{tmp_path / 'eval'}: cannot create its lock file" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "other, says",
    [
        ("scene", ["scene 'default' (the run's: 'sphere')"]),
        ("res16", ["synth res 16 (the run's: 32)"]),
    ],
)
def test_truth_from_another_synth_dataset_is_refused_saying_what_differs(
    run, others, tmp_path, capsys, other, says
):
    out = tmp_path / "eval"
    assert main(eval_args(run, out, "--data", str(others / other))) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {others / other}: not the dataset {run} was trained on" in err
    assert all(s in err for s in says), err
    assert "--allow-other-data evaluates on it anyway" in err and not out.exists()
    # forced, it is evaluated and the differences are kept in the report
    assert main(eval_args(run, out, "--data", str(others / other), "--force", "--limit", "1")) == 0
    assert all(
        s in " ".join(json.loads((out / "metrics.json").read_text())["data_mismatch"]) for s in says
    )


def test_a_copy_of_the_run_dataset_is_accepted(run, tiny_sphere, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_sphere, copy)
    assert main(eval_args(run, tmp_path / "eval", "--data", str(copy), "--limit", "1")) == 0
    assert "data_mismatch" not in json.loads((tmp_path / "eval" / "metrics.json").read_text())


def test_datasets_without_synth_metadata_are_compared_by_their_training_images(
    tiny_sphere, others, tmp_path, capsys
):
    bl = to_blender_layout(tiny_sphere, tmp_path / "bl")  # no meta.json: no synth fingerprint
    run = tmp_path / "run"
    train(TWO_STEPS, bl, run)
    shutil.copytree(bl, tmp_path / "bl_copy")
    assert (
        main(eval_args(run, tmp_path / "e1", "--data", str(tmp_path / "bl_copy"), "--limit", "1"))
        == 0
    )
    small = to_blender_layout(others / "res16", tmp_path / "bl16")
    assert main(eval_args(run, tmp_path / "e2", "--data", str(small))) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert (
        f"{small}: not the dataset {run} was trained on" in err
        and "image size 16x16 (the run's: 32x32)" in err
    )
    assert not (tmp_path / "e2").exists()
    fewer = tmp_path / "bl_fewer"  # the same images, one training camera less
    shutil.copytree(bl, fewer)
    t = json.loads((fewer / "transforms_train.json").read_text())
    t["frames"] = t["frames"][:-1]
    (fewer / "transforms_train.json").write_text(json.dumps(t))
    assert main(eval_args(run, tmp_path / "e3", "--data", str(fewer))) == EXIT_USER_ERROR
    n = len(t["frames"])
    assert f"{n} training cameras (the run's: {n + 1})" in capsys.readouterr().err
