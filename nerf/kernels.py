"""Fused kernels, built on first use with the machine's C++ compiler; plain PyTorch otherwise.

The hash-grid encoding is overhead-bound in plain PyTorch (dozens of large temporary tensors per
level). ``csrc/hashgrid.cpp`` does one pass over the points with OpenMP. It is compiled by
``torch.utils.cpp_extension`` with ``-O3 -march=native`` *on the machine that runs it* (so it uses
that CPU's vector units, AVX-512 where present), cached per CPU-feature set. When no compiler or
ninja is available, or the build fails, :func:`available` is False and callers use the reference
in :mod:`nerf.encodings` (one log line says so). ``NERFLAB_NO_KERNELS=1`` disables the kernels.

Positions receive no gradient through the fused encoding (NeRF training does not optimise them);
the table gradient is exact.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import torch

from pipeline.core.machine import cpu_flags

log = logging.getLogger(__name__)

_ext = None
_tried = False
_error: str | None = None


def _cpu_tag() -> str:
    return hashlib.sha256(" ".join(sorted(cpu_flags())).encode()).hexdigest()[:10]


def _load():
    global _ext, _tried, _error
    if _tried:
        return _ext
    _tried = True
    if os.environ.get("NERFLAB_NO_KERNELS"):
        _error = "disabled by NERFLAB_NO_KERNELS"
        return None
    try:
        from torch.utils.cpp_extension import load

        src = Path(__file__).parent / "csrc" / "hashgrid.cpp"
        build = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nerflab" / "kernels" / \
            f"torch{torch.__version__.replace('+', '_')}-{_cpu_tag()}"
        build.mkdir(parents=True, exist_ok=True)
        _ext = load(name="nerflab_hashgrid", sources=[str(src)], build_directory=str(build),
                    extra_cflags=["-O3", "-march=native", "-fopenmp"], extra_ldflags=["-fopenmp"], verbose=False)
    except Exception as e:  # no compiler, no ninja, build error: fall back to the reference
        _error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        log.warning("fused CPU kernels unavailable (%s); using the plain-PyTorch hash grid", _error)
        _ext = None
    return _ext


def available(device: torch.device) -> bool:
    return device.type == "cpu" and _load() is not None


def status() -> str:
    _load()
    return "fused C++/OpenMP hash grid" if _ext is not None else f"plain PyTorch hash grid ({_error})"


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, resolutions):
        ctx.save_for_backward(x)
        ctx.shape = table.shape
        ctx.resolutions = resolutions
        return _ext.hash_encode_forward(x, table, resolutions)

    @staticmethod
    def backward(ctx, grad_out):
        (x,) = ctx.saved_tensors
        _, t_size, feats = ctx.shape
        grad_table = _ext.hash_encode_backward(grad_out, x, t_size, feats, ctx.resolutions)
        return None, grad_table, None


def hash_encode(x: torch.Tensor, table: torch.Tensor, resolutions: list[int]) -> torch.Tensor:
    """Fused equivalent of :func:`nerf.encodings.hash_encode_reference` (float32)."""
    return _HashEncode.apply(x.detach().float().contiguous(), table, list(resolutions))
