"""Atomic file helpers and machine facts of the shared core."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.core import machine
from pipeline.core.fsutil import atomic_path, write_json_atomic, write_text_atomic


def test_atomic_path_replaces_only_on_success(tmp_path):
    target = tmp_path / "final.pt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half-writ")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final.pt"]  # no temporary left behind
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_two_writers_never_share_a_temporary_name(tmp_path):
    target = tmp_path / "step_100.pt"
    with atomic_path(target) as a, atomic_path(target) as b:
        assert a != b and a.parent == b.parent == tmp_path
        a.write_text("first")
        b.write_text("second")
    assert target.read_text() == "first"  # the outer block finished last


def test_text_and_json_writers_create_parents(tmp_path):
    write_text_atomic(tmp_path / "a" / "b.txt", "x")
    write_json_atomic(tmp_path / "c" / "d.json", {"k": Path("p")})
    assert (tmp_path / "a" / "b.txt").read_text() == "x"
    assert (tmp_path / "c" / "d.json").read_text() == '{\n  "k": "p"\n}\n'


def test_cpuinfo_is_read_once(monkeypatch):
    machine._cpuinfo.cache_clear()
    calls = []
    real = Path.read_text

    def counting(self, *a, **k):
        if str(self) == "/proc/cpuinfo":
            calls.append(1)
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", counting)
    machine.cpu_flags(), machine.cpu_has_bf16(), machine.machine_info()
    assert len(calls) <= 1
    machine._cpuinfo.cache_clear()


def test_machine_info_without_cpuinfo(monkeypatch):
    machine._cpuinfo.cache_clear()

    def missing(self, *a, **k):
        raise OSError("no /proc here")

    monkeypatch.setattr(Path, "read_text", missing)
    info = machine.machine_info()
    assert "cpu_flags" not in info and machine.cpu_has_bf16() is False and info["cpu_count"] >= 1
    machine._cpuinfo.cache_clear()


def test_atomic_files_get_the_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)
