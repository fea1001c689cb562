"""What machine this is: cores, CPU model and the SIMD features our fast paths choose from.

``/proc/cpuinfo`` is read once per process (Linux; elsewhere the flags are empty and every fast
path takes its portable fallback).
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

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
    info = {"platform": platform.platform(), "machine": platform.machine(), "cpu_count": os.cpu_count()}
    model, flags = _cpuinfo()
    if model is not None:
        info["cpu"] = model
    if flags:
        info["cpu_flags"] = sorted(f for f in flags if f.startswith(_RELEVANT))
    return info
