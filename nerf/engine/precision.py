"""Device and arithmetic precision of a run: where it trains, and whether its matmuls run under bf16
autocast.

:func:`resolve_precision` turns the config's ``"auto" | "fp32" | "bf16"`` into a decision plus the
reason that the run's meta.json records; :func:`autocast_factory` turns the decision into a context
factory (``None`` for fp32, so callers pay nothing when autocast is off). Whether this CPU has bf16
units is read at run time (:func:`pipeline.core.machine.cpu_has_bf16`).
"""

from __future__ import annotations

from typing import Callable, Literal

import torch

from pipeline.core.machine import cpu_has_bf16

Precision = Literal["fp32", "bf16"]


def pick_device() -> torch.device:
    """The GPU when torch sees one, else the CPU."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def resolve_precision(precision: str, device: torch.device) -> tuple[Precision, str]:
    """``(precision, reason)``: a requested ``fp32``/``bf16`` is kept; ``auto`` picks bf16 autocast
    where the device has bf16 units (a bf16-capable GPU, or a CPU with AMX-bf16/AVX512-bf16)."""
    if precision in ("fp32", "bf16"):
        return precision, f"{precision} requested"  # type: ignore[return-value]
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ("bf16", "auto: GPU supports bf16") if ok else ("fp32", "auto: GPU lacks bf16")
    if cpu_has_bf16():
        return (
            "bf16",
            "auto: CPU has AMX/AVX512-bf16 units (bf16 autocast runs the matmuls on them)",
        )
    return "fp32", "auto: CPU has no bf16 units"


def autocast_factory(precision: str, device: torch.device) -> Callable | None:
    """A zero-argument factory of the autocast context for ``precision`` (None for fp32)."""
    if precision != "bf16":
        return None
    return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)
