"""Any output name the file system accepts works: the staging, temporary and lock names built from
a long name are shortened to fit (``pipeline.core.fsutil.short_stem``), and a name the file system
refuses is an error naming it (exit 2), not a traceback."""

from __future__ import annotations

import os

import pytest

from pipeline.commands.main import main
from pipeline.core.fsutil import (
    NAME_MAX,
    atomic_directory,
    directory_lock,
    lock_path,
    remove_dead_leftovers,
    short_stem,
    write_json_atomic,
)


@pytest.mark.parametrize("length", [240, NAME_MAX - len(".json")])
def test_a_long_name_is_written_and_locked(tmp_path, length):
    name = "n" * length
    with directory_lock(tmp_path / name, "test output"):
        with atomic_directory(tmp_path / name) as tmp:
            (tmp / "a.txt").write_text("a")
        write_json_atomic(tmp_path / f"{name}.json", {"ok": True})
    assert (tmp_path / name / "a.txt").read_text() == "a"
    assert (tmp_path / f"{name}.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, f"{name}.json"])


def test_the_longest_name_gets_a_lock_that_fits(tmp_path):
    name = "l" * NAME_MAX
    assert len(lock_path(tmp_path / name).name.encode()) <= NAME_MAX
    with directory_lock(tmp_path / name, "test output") as lock:
        assert lock.exists()
    assert list(tmp_path.iterdir()) == []


def test_long_names_sharing_their_start_get_distinct_stems():
    a, b = "x" * 230 + "a", "x" * 230 + "b"
    assert short_stem(a) != short_stem(b)
    assert short_stem("out") == "out"
    assert len(short_stem("é" * 200).encode()) <= NAME_MAX  # bytes, not characters, are counted


def test_a_dead_writers_staging_of_a_long_name_is_removed(tmp_path, dead_pid):
    from pipeline.core.fsutil import host_tag

    name = "d" * 240
    left = tmp_path / f".{short_stem(name)}.tmp-{dead_pid}-{host_tag()}-0123abcd"
    left.mkdir()
    assert remove_dead_leftovers(tmp_path / name) == [left]


def test_render_to_a_240_character_out_works(run, tmp_path):
    out = tmp_path / ("r" * 240)
    assert main(["render", str(run), "--out", str(out), "--limit", "1", "-q"]) == 0
    assert any(out.glob("*.png"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


def test_a_name_too_long_for_the_file_system_is_an_error_naming_it(run, tmp_path, capsys):
    out = tmp_path / ("z" * (NAME_MAX + 1))
    assert main(["render", str(run), "--out", str(out), "--limit", "1", "-q"]) == 2
    err = capsys.readouterr().err
    assert "nerflab render: error:" in err and "too long" in err and "Traceback" not in err
    assert os.listdir(tmp_path) == []
