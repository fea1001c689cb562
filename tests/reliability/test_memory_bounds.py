"""pipeline.core.machine: the available memory, and refusing work that would not fit in it."""

from __future__ import annotations

import logging

import pytest

from pipeline.core import machine
from pipeline.core.errors import NerflabError
from pipeline.core.machine import ResourceError, check_memory, format_bytes

GiB = 2**30


@pytest.mark.parametrize(
    "n, text",
    [
        (0, "0 B"),
        (1023, "1023 B"),
        (1536, "1.5 KiB"),
        (3 * 2**20, "3.0 MiB"),
        (int(30.5 * GiB), "30.5 GiB"),
        (5 * 2**40, "5.0 TiB"),
        (2**52, "4096.0 TiB"),
    ],
)
def test_format_bytes(n, text):
    assert format_bytes(n) == text


def test_meminfo_available_reads_kilobytes():
    text = "MemTotal:       32000000 kB\nMemFree:         1000 kB\nMemAvailable:   19084083 kB\n"
    assert machine.meminfo_available(text) == 19084083 * 1024
    assert machine.meminfo_available("MemTotal: 1 kB\n") is None  # kernels before 3.14


def test_cgroup_v2_headroom_counts_reclaimable_cache(tmp_path):
    (tmp_path / "memory.max").write_text(f"{8 * GiB}\n")
    (tmp_path / "memory.current").write_text(f"{6 * GiB}\n")
    (tmp_path / "memory.stat").write_text(f"anon 1\ninactive_file {1 * GiB}\n")
    assert machine.cgroup_headroom(tmp_path) == 3 * GiB


def test_cgroup_without_a_limit_is_no_bound(tmp_path):
    (tmp_path / "memory.max").write_text("max\n")
    (tmp_path / "memory.current").write_text("100\n")
    v1 = tmp_path / "memory"
    v1.mkdir()
    (v1 / "memory.limit_in_bytes").write_text("9223372036854771712\n")
    (v1 / "memory.usage_in_bytes").write_text("100\n")
    assert machine.cgroup_headroom(tmp_path) is None
    assert machine.cgroup_headroom(tmp_path / "nothing") is None


def test_cgroup_v1_limit(tmp_path):
    v1 = tmp_path / "memory"
    v1.mkdir()
    (v1 / "memory.limit_in_bytes").write_text(f"{4 * GiB}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{5 * GiB}\n")
    assert machine.cgroup_headroom(tmp_path) == 0  # over the limit: nothing left, not negative


def test_available_memory_here_is_a_positive_number():
    avail = machine.available_memory_bytes()
    assert avail is None or avail > 0


def test_check_memory_refuses_above_the_safety_fraction():
    check_memory(int(0.79 * 10 * GiB), "small work", available=10 * GiB)  # fits: nothing happens
    with pytest.raises(ResourceError) as e:
        check_memory(int(30.5 * GiB), "rendering 16000x16000", available=int(18.2 * GiB))
    assert isinstance(e.value, NerflabError)
    assert str(e.value).startswith(
        "rendering 16000x16000 needs about 30.5 GiB, 18.2 GiB available (work above 80%"
    )


def test_check_memory_reads_the_machine_by_default(monkeypatch):
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 1 * GiB)
    with pytest.raises(ResourceError, match="needs about 2.0 GiB, 1.0 GiB available"):
        check_memory(2 * GiB, "x")


def test_allow_logs_instead_of_refusing(caplog):
    with caplog.at_level(logging.WARNING, logger="pipeline.core.machine"):
        check_memory(100 * GiB, "big work", allow=True, available=GiB)
    assert (
        "big work needs about 100.0 GiB, 1.0 GiB available" in caplog.text
        and "going ahead" in caplog.text
    )


def test_unknown_memory_is_not_a_refusal(monkeypatch):
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: None)
    check_memory(10**15, "anything")
