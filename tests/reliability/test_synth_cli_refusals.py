"""``python -m synth`` refuses what it cannot do before rendering: exit 2, a message naming the
file and the problem, and nothing left at the destination."""

from __future__ import annotations

import os

import numpy as np
import pytest

import synth.dataset as D
from pipeline.commands.main import main as nerflab_main
from pipeline.core import machine
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError


def _nerflab_synth(argv):
    return nerflab_main(["synth", *argv])


GiB = 2**30
TINY = [
    "--scene",
    "sphere",
    "--res",
    "16",
    "--views",
    "2",
    "--spp",
    "1",
    "-q",
]  # sphere: no texture to make

HOLD = """
import sys, time
from pipeline.core.fsutil import directory_lock
with directory_lock(sys.argv[1], "synth dataset"):
    print("locked", flush=True)
    time.sleep(60)
"""


@pytest.fixture
def no_render(monkeypatch):
    """Rendering fails the test: every refusal here must come before it (textures: a flat 4x4,
    not 1 s of work)."""

    def render(*a, **k):
        raise AssertionError("the renderer was built: the refusal came too late")

    monkeypatch.setattr(D, "make_renderer", render)
    monkeypatch.setattr(D, "make_texture", lambda spec: np.full((4, 4, 3), 0.5, np.float32))


@pytest.fixture
def small_machine(monkeypatch):
    """A machine with 18.2 GiB available, whatever this one has."""
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: int(18.2 * GiB))


def nothing_at(parent, name="out") -> bool:
    """No ``name``, no staging directory, no lock file of it in ``parent``."""
    return not any(p.name == name or p.name.startswith(f".{name}.") for p in parent.iterdir())


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--res", "0"),
        ("--res", "-16"),
        ("--res", "abc"),
        ("--views", "0"),
        ("--spp", "0"),
        ("--spp", "-1"),
        ("--max-depth", "0"),
    ],
)
def test_non_positive_counts_are_refused_naming_the_flag(tmp_path, capsys, no_render, flag, value):
    with pytest.raises(SystemExit) as e:
        _nerflab_synth(["--out", str(tmp_path / "out"), *TINY, flag, value])
    assert e.value.code == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"argument {flag}: must be a positive integer" in err and f"got {value}" in err.replace(
        "'", ""
    )
    assert nothing_at(tmp_path)


def test_a_render_too_large_for_memory_is_refused(tmp_path, capsys, no_render, small_machine):
    assert (
        _nerflab_synth(["--out", str(tmp_path / "out"), *TINY, "--res", "16000"]) == EXIT_USER_ERROR
    )
    err = capsys.readouterr().err
    assert "error: rendering 16000x16000 needs about 62.0 GiB, 18.2 GiB available" in err
    assert "--allow-large" in err  # the CLI, not the library, names the flag
    assert "Traceback" not in err and nothing_at(tmp_path)


def test_allow_large_goes_past_the_memory_check(
    tmp_path, capsys, caplog, monkeypatch, no_render, small_machine
):
    def stop(p, out_dir, progress):
        raise NerflabError(f"{out_dir}: stopped where rendering would start")

    monkeypatch.setattr(D, "_render_into", stop)
    args = ["--out", str(tmp_path / "out"), *TINY, "--res", "16000", "--allow-large"]
    assert _nerflab_synth(args) == EXIT_USER_ERROR
    assert "stopped where rendering would start" in capsys.readouterr().err
    assert "rendering 16000x16000 needs about 62.0 GiB" in caplog.text  # a warning, not a refusal
    assert nothing_at(tmp_path)


@pytest.mark.parametrize("extra", [[], ["--allow-large"]])
def test_a_resolution_beyond_the_renderers_arrays_is_refused(tmp_path, capsys, no_render, extra):
    assert (
        _nerflab_synth(["--out", str(tmp_path / "out"), *TINY, "--res", "100000", *extra])
        == EXIT_USER_ERROR
    )
    err = capsys.readouterr().err
    assert (
        "error: res 100000 makes images of 10000000000 pixels" in err
        and f"limits res to {D.MAX_RES}" in err
    )
    assert "Traceback" not in err and nothing_at(tmp_path)


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_out_naming_a_file_is_refused(tmp_path, capsys, no_render, force):
    f = tmp_path / "out"
    f.write_text("keep me")
    assert _nerflab_synth(["--out", str(f), *TINY, *force]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert f"error: {f}: exists and is not a directory" in err
    assert "--force" not in err  # it would not help
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_out_below_a_file_is_refused(tmp_path, capsys, no_render):
    (tmp_path / "f").write_text("keep me")
    assert _nerflab_synth(["--out", str(tmp_path / "f" / "out"), *TINY]) == EXIT_USER_ERROR
    assert f"{tmp_path / 'f'} is a file, not a directory" in capsys.readouterr().err
    assert (tmp_path / "f").read_text() == "keep me"


def test_out_in_a_place_without_write_permission_is_refused(
    tmp_path, capsys, no_render, monkeypatch
):
    real_open = os.open

    def denied(path, *a, **k):  # what a 0o555 parent does to a non-root user
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", denied)
    assert _nerflab_synth(["--out", str(tmp_path / "out"), *TINY]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert (
        f"error: {tmp_path / 'out'}: cannot create its lock file" in err
        and "Permission denied" in err
    )
    assert nothing_at(tmp_path)


def test_out_in_a_read_only_directory_is_refused_for_real(read_only_dir, capsys, no_render):
    assert _nerflab_synth(["--out", str(read_only_dir / "out"), *TINY]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert (
        f"error: {read_only_dir / 'out'}: cannot create its lock file" in err
        and "Permission denied" in err
    )
    assert list(read_only_dir.iterdir()) == []


def test_a_second_synth_on_one_out_is_refused_at_once(tmp_path, capsys, no_render, child):
    holder = child(HOLD, tmp_path / "out")  # what a first synth holds while it renders
    holder.ready()
    assert _nerflab_synth(["--out", str(tmp_path / "out"), *TINY]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert (
        f"error: {tmp_path / 'out'}: "
        f"another process is writing this synth dataset: pid {holder.pid}" in err
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.lock"]  # the holder's, untouched


def test_a_tiny_render_takes_and_releases_the_lock(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(D, "make_texture", lambda spec: np.full((4, 4, 3), 0.5, np.float32))
    assert _nerflab_synth(["--out", str(tmp_path / "out"), *TINY]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no lock file, no staging left
    assert (tmp_path / "out" / "meta.json").is_file()
    assert (
        _nerflab_synth(["--out", str(tmp_path / "out"), *TINY]) == 0
    )  # up to date: nothing rendered, no lock needed
    assert "up to date" in capsys.readouterr().out
