"""A lock file is never written through a symbolic link (it would overwrite the file it names)."""

from __future__ import annotations

import pytest

from pipeline.commands.main import main
from pipeline.core.fsutil import NotWritableError, directory_lock, lock_path


def test_a_symlink_where_the_lock_goes_is_refused_and_its_target_kept(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "R"
    lock_path(out).symlink_to(victim)
    with pytest.raises(NotWritableError, match="is a symbolic link"):
        with directory_lock(out, "render"):
            pass
    assert victim.read_text() == "precious"


def test_the_cli_names_the_link(tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "data").mkdir()
    lock_path(tmp_path / "R").symlink_to(victim)
    code = main(["pose", str(tmp_path / "data"), "--out", str(tmp_path / "R")])
    assert code == 2 and "is a symbolic link" in capsys.readouterr().err
    assert victim.read_text() == "precious"
