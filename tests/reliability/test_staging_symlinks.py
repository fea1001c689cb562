"""Staging directories and temporary files are never reached through a symbolic link: one planted
at their name is not followed, and one swapped in while they are written is refused, not renamed
into place; the file or directory it points to is left as it was."""

from __future__ import annotations

import os
import stat
import uuid

import pytest

from pipeline.core import fsutil
from pipeline.core.fsutil import (
    NotWritableError,
    atomic_directory,
    atomic_path,
    host_tag,
    remove_dead_leftovers,
    write_text_atomic,
)


@pytest.fixture
def victim(tmp_path):
    """A directory holding a file, which a link must not reach."""
    d = tmp_path / "victim"
    d.mkdir()
    (d / "precious.txt").write_text("precious")
    return d


def test_a_link_planted_at_the_staging_name_is_not_followed(tmp_path, victim, monkeypatch):
    names = iter(["aaaaaaaa" + "0" * 24, "bbbbbbbb" + "0" * 24])
    monkeypatch.setattr(fsutil.uuid, "uuid4", lambda: uuid.UUID(next(names)))
    planted = tmp_path / f".out.tmp-{os.getpid()}-{host_tag()}-aaaaaaaa"
    planted.symlink_to(victim)
    with atomic_directory(tmp_path / "out") as tmp:
        assert not tmp.is_symlink() and tmp.name.endswith("bbbbbbbb")
        (tmp / "a.txt").write_text("new")
    assert (tmp_path / "out" / "a.txt").read_text() == "new"
    assert not (tmp_path / "out").is_symlink()
    assert sorted(p.name for p in victim.iterdir()) == ["precious.txt"]
    assert planted.is_symlink()  # not ours: left alone


def test_a_staging_directory_swapped_for_a_link_is_not_renamed_into_place(tmp_path, victim):
    with pytest.raises(NotWritableError, match="replaced by a symbolic link"):
        with atomic_directory(tmp_path / "out") as tmp:
            tmp.rmdir()
            tmp.symlink_to(victim)
    assert not os.path.lexists(tmp_path / "out")
    assert sorted(p.name for p in victim.iterdir()) == ["precious.txt"]
    assert os.listdir(tmp_path) == ["victim"]  # the link at our staging name is removed


def test_a_temporary_file_swapped_for_a_link_is_refused_and_its_target_kept(tmp_path):
    secret = tmp_path / "secret"
    secret.write_text("precious")
    secret.chmod(0o600)
    out = tmp_path / "out.json"
    with pytest.raises(NotWritableError, match="replaced by a symbolic link"):
        with atomic_path(out) as tmp:
            tmp.unlink()
            tmp.symlink_to(secret)
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600  # no chmod through the link
    assert secret.read_text() == "precious"
    assert not os.path.lexists(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["secret"]


def test_text_is_never_written_through_a_link_at_the_temporary_name(tmp_path, monkeypatch):
    secret = tmp_path / "secret"
    secret.write_text("precious")
    real_mkstemp = fsutil.tempfile.mkstemp

    def mkstemp_then_swapped(*a, **k):  # another user swaps the file for a link at once
        fd, name = real_mkstemp(*a, **k)
        os.unlink(name)
        os.symlink(secret, name)
        return fd, name

    monkeypatch.setattr(fsutil.tempfile, "mkstemp", mkstemp_then_swapped)
    with pytest.raises(NotWritableError, match="symbolic link"):
        write_text_atomic(tmp_path / "out.txt", "overwritten")
    assert secret.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["secret"]


def test_a_planted_link_is_never_put_back_as_the_previous_version(tmp_path, victim, dead_pid):
    planted = tmp_path / f".out.old-{dead_pid}-{host_tag()}-0123abcd"
    planted.symlink_to(victim)
    remove_dead_leftovers(tmp_path / "out")
    assert not os.path.lexists(tmp_path / "out")
    assert not os.path.lexists(planted)  # the link is removed, not what it points to
    assert sorted(p.name for p in victim.iterdir()) == ["precious.txt"]
