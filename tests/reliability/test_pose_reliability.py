"""``nerflab pose`` under faults: a second writer, ``--out`` a file or unwritable, and views that
are all the same picture. Each refusal comes before COLMAP runs: exit 2, a message naming the
problem, the inputs untouched, nothing written."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from pipeline.commands.main import main
from pipeline.core import imageio
from pipeline.core.errors import EXIT_USER_ERROR
from pipeline.core.fsutil import directory_lock
from pipeline.pose import stage


@pytest.fixture
def no_sfm(monkeypatch):
    """COLMAP running fails the test: every refusal here must come before it."""

    def sfm(*a, **k):
        raise AssertionError("COLMAP ran: the refusal came too late")

    monkeypatch.setattr(stage, "run_sfm", sfm)


def textured(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 1, (24, 24, 3))


def folder(path, images) -> dict:
    """A plain folder of PNGs; returns their bytes (to check the inputs stay byte-identical)."""
    path.mkdir()
    for i, img in enumerate(images):
        imageio.write_png(path / f"{i:02d}.png", img)
    return {p.name: p.read_bytes() for p in path.iterdir()}


@pytest.mark.parametrize(
    "jitter", [0.0, 0.5 / 255]
)  # byte-identical copies, and a re-encode off by < 1 step
def test_views_that_are_all_the_same_picture_are_refused_as_such(tmp_path, capsys, no_sfm, jitter):
    img = textured(0)
    rng = np.random.default_rng(1)
    before = folder(
        tmp_path / "same",
        [np.clip(img + jitter * rng.choice([-1, 1], img.shape), 0, 1) for _ in range(6)],
    )
    out = tmp_path / "pose"
    assert main(["pose", str(tmp_path / "same"), "--out", str(out)]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {tmp_path / 'same'}: all 6 views are the same picture" in err
    assert "the camera did not move" in err and "texture" not in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["same"]
    assert {p.name: p.read_bytes() for p in (tmp_path / "same").iterdir()} == before


def test_views_that_differ_are_not_taken_for_the_same_picture(tmp_path, capsys, monkeypatch):
    folder(tmp_path / "moved", [textured(0)] * 5 + [textured(1)])  # one view differs: SfM decides

    def sfm(*a, **k):
        raise stage.PoseError("stopped where COLMAP would start")

    monkeypatch.setattr(stage, "run_sfm", sfm)
    assert (
        main(["pose", str(tmp_path / "moved"), "--out", str(tmp_path / "pose")]) == EXIT_USER_ERROR
    )
    assert "stopped where COLMAP would start" in capsys.readouterr().err


def test_a_pose_run_into_a_locked_output_is_refused(tiny_sphere, tmp_path, capsys, no_sfm):
    out = tmp_path / "pose"
    with directory_lock(out, "pose dataset"):
        assert main(["pose", str(tiny_sphere), "--out", str(out)]) == EXIT_USER_ERROR
    assert (
        f"{out}: another process is writing this pose dataset: pid {os.getpid()}"
        in capsys.readouterr().err
    )
    assert not out.exists()


def test_out_naming_a_file_is_refused(tiny_sphere, tmp_path, capsys, no_sfm):
    f = tmp_path / "pose"
    f.write_text("keep me")
    assert main(["pose", str(tiny_sphere), "--out", str(f)]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {f}: exists and is not a directory" in err and "Traceback" not in err
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["pose"]


def test_out_where_nothing_can_be_written_is_refused(
    tiny_sphere, tmp_path, capsys, no_sfm, lock_files_denied
):
    data = tmp_path / "data"
    shutil.copytree(tiny_sphere, data)
    assert main(["pose", str(data), "--out", str(tmp_path / "pose")]) == EXIT_USER_ERROR
    assert f"{tmp_path / 'pose'}: cannot create its lock file" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
