"""pipeline.core.fsutil.directory_lock: one writer per directory, across real processes."""

from __future__ import annotations

import json
import logging
import os
import socket

import pytest

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import LockedError, NotWritableError, directory_lock, lock_path

HOLD = """
import sys, time
from pipeline.core.fsutil import directory_lock
with directory_lock(sys.argv[1], "test dataset"):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def test_the_lock_file_is_a_sibling_named_after_the_directory(tmp_path):
    assert lock_path(tmp_path / "data") == tmp_path / ".data.lock"


def test_the_lock_file_names_its_owner_and_goes_away_on_release(tmp_path):
    with directory_lock(tmp_path / "out", "test dataset") as path:
        rec = json.loads(path.read_text())
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname()
        assert rec["what"] == "test dataset" and rec["since"] and isinstance(rec["command"], list)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_a_second_process_is_refused_at_once_with_the_holders_pid(tmp_path, child):
    holder = child(HOLD, tmp_path / "out", 60)
    assert holder.ready() == "locked"
    with pytest.raises(LockedError) as e, directory_lock(tmp_path / "out", "test dataset"):
        pytest.fail("a second holder got the lock")
    msg = str(e.value)
    assert isinstance(e.value, NerflabError)
    assert msg.startswith(f"{tmp_path / 'out'}: another process is writing this test dataset")
    assert f"pid {holder.pid} on host {socket.gethostname()} since " in msg


def test_the_lock_of_a_killed_holder_is_taken_over(tmp_path, child, caplog):
    holder = child(HOLD, tmp_path / "out", 60)
    holder.ready()
    holder.kill9()
    assert (
        json.loads(lock_path(tmp_path / "out").read_text())["pid"] == holder.pid
    )  # its file stays behind
    with (
        caplog.at_level(logging.INFO, logger="pipeline.core.fsutil"),
        directory_lock(tmp_path / "out", "test dataset") as path,
    ):
        assert json.loads(path.read_text())["pid"] == os.getpid()
    taken = [r.getMessage() for r in caplog.records if "taken over" in r.getMessage()]
    assert len(taken) == 1 and f"pid {holder.pid}" in taken[0] and "gone" in taken[0]
    assert not path.exists()


def test_a_holder_that_exits_leaves_nothing_and_frees_the_lock(tmp_path, child, caplog):
    holder = child(HOLD, tmp_path / "out", 0)
    holder.ready()
    holder.finish()
    assert list(tmp_path.iterdir()) == []
    with (
        caplog.at_level(logging.INFO, logger="pipeline.core.fsutil"),
        directory_lock(tmp_path / "out"),
    ):
        pass
    assert not any("taken over" in r.getMessage() for r in caplog.records)


def test_one_process_cannot_take_its_own_lock_twice(tmp_path):
    with (
        directory_lock(tmp_path / "out"),
        pytest.raises(LockedError, match=f"pid {os.getpid()}"),
        directory_lock(tmp_path / "out"),
    ):
        pass
    with directory_lock(tmp_path / "out"):  # released: free again
        pass


def test_a_file_in_the_way_is_named(tmp_path):
    (tmp_path / "f").write_text("x")
    with (
        pytest.raises(NotWritableError, match=f"{tmp_path / 'f'} is a file, not a directory"),
        directory_lock(tmp_path / "f" / "sub" / "out"),
    ):
        pass
    assert (tmp_path / "f").read_text() == "x"


def test_an_unwritable_parent_is_named(tmp_path, monkeypatch, lock_files_denied):
    with pytest.raises(NotWritableError) as e, directory_lock(tmp_path / "out"):
        pass
    assert str(e.value).startswith(f"{tmp_path / 'out'}: cannot create its lock file")
    assert "Permission denied" in str(e.value)


def test_a_read_only_parent_is_refused_for_real(read_only_dir):
    with (
        pytest.raises(NotWritableError, match="Permission denied"),
        directory_lock(read_only_dir / "out"),
    ):
        pass
    assert list(read_only_dir.iterdir()) == []
