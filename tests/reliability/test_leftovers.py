"""Temporaries of writers that died (kill -9) are removed at the next write of the same target."""

from __future__ import annotations

import os
import time

import pytest

from pipeline.core.fsutil import (
    atomic_directory,
    atomic_path,
    host_tag,
    remove_dead_leftovers,
    write_text_atomic,
)

IN_DIRECTORY = """
import sys, time
from pathlib import Path
from pipeline.core.fsutil import atomic_directory
with atomic_directory(sys.argv[1]) as tmp:
    (tmp / "half.txt").write_text("half-written")
    print(tmp.name, flush=True)
    time.sleep(60)
"""

IN_FILE = """
import sys, time
from pipeline.core.fsutil import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_text("half-written")
    print(tmp.name, flush=True)
    time.sleep(60)
"""


def names(d) -> list[str]:
    return sorted(p.name for p in d.iterdir())


def test_staging_of_a_killed_writer_is_removed_by_the_next_write(tmp_path, child):
    out = tmp_path / "out"
    writer = child(IN_DIRECTORY, out)
    staging = writer.ready()
    assert staging.startswith(f".out.tmp-{writer.pid}-{host_tag()}-")
    writer.kill9()
    assert names(tmp_path) == [staging]  # kill -9 ran no cleanup
    with atomic_directory(out) as tmp:
        (tmp / "done.txt").write_text("complete")
    assert names(tmp_path) == ["out"] and names(out) == ["done.txt"]


def test_staging_of_a_live_writer_is_left_alone(tmp_path, child):
    out = tmp_path / "out"
    writer = child(IN_DIRECTORY, out)
    staging = writer.ready()
    with atomic_directory(out) as tmp:
        (tmp / "done.txt").write_text("complete")
    assert names(tmp_path) == sorted(["out", staging])


def test_temporary_file_of_a_killed_writer_is_removed_by_the_next_write(tmp_path, child):
    target = tmp_path / "final.pt"
    writer = child(IN_FILE, target)
    tmp_name = writer.ready()
    assert tmp_name.startswith(f".final.pt.{writer.pid}-{host_tag()}.") and tmp_name.endswith(
        ".tmp"
    )
    writer.kill9()
    assert names(tmp_path) == [tmp_name]
    write_text_atomic(target, "new")
    assert names(tmp_path) == ["final.pt"] and target.read_text() == "new"


def test_temporary_file_of_a_live_writer_is_left_alone(tmp_path, child):
    target = tmp_path / "final.pt"
    writer = child(IN_FILE, target)
    tmp_name = writer.ready()
    write_text_atomic(target, "new")
    assert names(tmp_path) == sorted(["final.pt", tmp_name])


def test_leftovers_of_another_host_or_another_target_are_kept(tmp_path, dead_pid):
    other_host = host_tag("some-other-host")
    keep = [
        f".out.tmp-{dead_pid}-{other_host}-0123abcd",
        f".out.old-{dead_pid}-{other_host}-0123abcd",
        f".out2.tmp-{dead_pid}-{host_tag()}-0123abcd",
        f".out.txt.{dead_pid}-{host_tag()}.abcd_123.tmp",
    ]
    for n in keep:
        (tmp_path / n).mkdir()
    dead = [
        f".out.tmp-{dead_pid}-{host_tag()}-0123abcd",
        f".out.old-{dead_pid}-{host_tag()}-89abcdef",
    ]
    for n in dead:
        (tmp_path / n).mkdir()
        (tmp_path / n / "x").write_text("x")
    (tmp_path / "out").mkdir()
    removed = remove_dead_leftovers(tmp_path / "out")
    assert sorted(p.name for p in removed) == sorted(dead)
    assert names(tmp_path) == sorted(keep + ["out"])


@pytest.mark.parametrize(
    "name, is_dir", [(".out.tmp-0123abcd", True), (".out.abcd_123.tmp", False)]
)
def test_old_names_without_a_pid_go_only_once_a_day_old(tmp_path, name, is_dir):
    """Written before pids were in the names: no owner can be checked, so only age tells."""
    p = tmp_path / name
    if is_dir:
        p.mkdir()
        (p / "inner.txt").write_text("x")
    else:
        p.write_text("x")
    assert (
        remove_dead_leftovers(tmp_path / "out") == [] and p.exists()
    )  # fresh: perhaps a live writer
    two_days_ago = time.time() - 2 * 86400
    for q in ([p / "inner.txt"] if is_dir else []) + [p]:
        os.utime(q, (two_days_ago, two_days_ago))
    assert remove_dead_leftovers(tmp_path / "out") == [p] and not p.exists()


def test_an_old_staging_dir_with_a_fresh_file_inside_is_kept(tmp_path):
    p = tmp_path / ".out.tmp-0123abcd"
    p.mkdir()
    (p / "inner.txt").write_text("being written")
    two_days_ago = time.time() - 2 * 86400
    os.utime(p, (two_days_ago, two_days_ago))
    assert remove_dead_leftovers(tmp_path / "out") == [] and p.exists()


def test_a_failed_atomic_write_still_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "a.json") as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    with pytest.raises(RuntimeError), atomic_directory(tmp_path / "d") as tmp:
        (tmp / "x").write_text("half")
        raise RuntimeError("boom")
    assert names(tmp_path) == []


def test_a_writer_killed_between_its_renames_gets_the_previous_version_back(tmp_path, dead_pid):
    """kill -9 after ``final -> .old`` and before ``.tmp -> final``: no final,
    the old one is whole."""
    old = tmp_path / f".out.old-{dead_pid}-{host_tag()}-0123abcd"
    old.mkdir()
    (old / "meta.json").write_text("previous")
    (tmp_path / f".out.tmp-{dead_pid}-{host_tag()}-89abcdef").mkdir()
    assert [p.name for p in remove_dead_leftovers(tmp_path / "out")] == [
        f".out.tmp-{dead_pid}-{host_tag()}-89abcdef"
    ]
    assert names(tmp_path) == ["out"] and (tmp_path / "out" / "meta.json").read_text() == "previous"
