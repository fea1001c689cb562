"""What machine this is: cores, CPU model and the SIMD features our fast paths choose from, and
how much memory is available before a piece of work starts (:func:`check_memory`).

``/proc/cpuinfo`` is read once per process (Linux; elsewhere the flags are empty and every fast
path takes its portable fallback). Memory is read afresh on every call (it changes).
"""

from __future__ import annotations

import functools
import logging
import os
import platform
from pathlib import Path

from pipeline.core.errors import NerflabError

log = logging.getLogger(__name__)

_RELEVANT = ("avx", "amx", "fma", "sse4")


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str | None, tuple[str, ...]]:
    """(CPU model name, all CPU flags) of the first processor in ``/proc/cpuinfo``."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None, ()
    model, flags = None, ()
    for line in text.splitlines():
        if model is None and line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
        elif not flags and line.startswith("flags"):
            flags = tuple(line.split(":", 1)[1].split())
        if model is not None and flags:
            break
    return model, flags


def cpu_flags() -> frozenset[str]:
    """Every feature flag the CPU reports (``avx512f``, ``amx_bf16``, ...); empty where unknown."""
    return frozenset(_cpuinfo()[1])


def cpu_has_bf16() -> bool:
    """AMX-bf16 or AVX512-bf16 on this CPU (read at run time; the portable fallback is fp32)."""
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def machine_info() -> dict:
    """Platform, cores, CPU model and the SIMD features relevant to our fast paths."""
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    model, flags = _cpuinfo()
    if model is not None:
        info["cpu"] = model
    if flags:
        info["cpu_flags"] = sorted(f for f in flags if f.startswith(_RELEVANT))
    return info


# --- memory ---------------------------------------------------------------------------------------

SAFETY_FRACTION = 0.8  # work estimated above this fraction of the available memory is refused
_UNLIMITED = 1 << 60  # cgroup v1 writes "no limit" as a number near 2**63


class ResourceError(NerflabError):
    """The machine does not have what a piece of work is estimated to need (memory, ...)."""


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units with one decimal: ``format_bytes(3 * 2**30) == "3.0 GiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def meminfo_available(text: str) -> int | None:
    """``MemAvailable`` in bytes from the text of ``/proc/meminfo`` (None when it is not there)."""
    for line in text.splitlines():
        if line.startswith("MemAvailable:"):
            value, *unit = line.split(":", 1)[1].split()
            return int(value) * (1024 if unit and unit[0].lower() == "kb" else 1)
    return None


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # cgroup v2 writes "max" for no limit


def _stat_value(path: Path, key: str) -> int:
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key and value.strip().isdigit():
                return int(value)
    except OSError:
        pass
    return 0


def cgroup_headroom(root: Path = Path("/sys/fs/cgroup")) -> int | None:
    """Bytes this process's memory cgroup may still take (limit - usage + reclaimable file cache).

    Reads cgroup v2 (``memory.max``, ``memory.current``) or v1 (``memory/memory.limit_in_bytes``,
    ``memory/memory.usage_in_bytes``) under ``root``; None when there is no cgroup or no limit.
    """
    for limit_f, usage_f, stat_f, inactive in (
        (root / "memory.max", root / "memory.current", root / "memory.stat", "inactive_file"),
        (
            root / "memory" / "memory.limit_in_bytes",
            root / "memory" / "memory.usage_in_bytes",
            root / "memory" / "memory.stat",
            "total_inactive_file",
        ),
    ):
        limit, usage = _read_int(limit_f), _read_int(usage_f)
        if limit is not None and usage is not None and limit < _UNLIMITED:
            return max(0, limit - usage + _stat_value(stat_f, inactive))
    return None


def available_memory_bytes() -> int | None:
    """Memory a new allocation can get without swapping, in bytes; None where it cannot be told.

    ``MemAvailable`` of ``/proc/meminfo`` (Linux), else ``os.sysconf`` free pages (other Unixes:
    an underestimate, since it counts no reclaimable cache); the smaller of that and the headroom of
    a cgroup memory limit (containers, where ``/proc/meminfo`` shows the host's memory).
    """
    try:
        avail = meminfo_available(Path("/proc/meminfo").read_text())
    except OSError:
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    cg = cgroup_headroom()
    if cg is not None:
        avail = cg if avail is None else min(avail, cg)
    return avail


def check_memory(
    estimate_bytes: int, what: str, allow: bool = False, available: int | None = None
) -> None:
    """Refuse work estimated to need more than :data:`SAFETY_FRACTION` of the available memory.

    The margin covers what the estimate leaves out (the interpreter, libraries, other processes
    growing meanwhile); running out of memory half-way kills the process with nothing to say why.

    Args:
        estimate_bytes: the work's estimated peak memory beyond what the process already holds.
        what: the work, as the message's subject ("rendering 16000x16000").
        allow: log a warning instead of refusing.
        available: bytes available (default :func:`available_memory_bytes`; tests pass a number).

    Raises:
        ResourceError: e.g. "rendering 16000x16000 needs about 61.5 GiB, 18.2 GiB available ...".
    """
    available = available_memory_bytes() if available is None else available
    if available is None:
        log.info(
            "%s needs about %s; the available memory is unknown here, not checked",
            what,
            format_bytes(estimate_bytes),
        )
        return
    if estimate_bytes <= SAFETY_FRACTION * available:
        return
    msg = (
        f"{what} needs about {format_bytes(estimate_bytes)}, {format_bytes(available)} available "
        f"(work above {SAFETY_FRACTION:.0%} of the available memory is refused)"
    )
    if allow:
        log.warning("%s; going ahead as asked", msg)
        return
    raise ResourceError(f"{msg}; make the work smaller, or free memory, or allow it explicitly")
