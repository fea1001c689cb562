"""Fused kernels, built on first use with the machine's C++ compiler; plain PyTorch otherwise.

``csrc/hashgrid.cpp`` computes the hash-grid encoding in one OpenMP pass over the points;
``csrc/march.cpp`` marches rays through the occupancy grid, counting each ray's samples and then
filling them, in two OpenMP passes over the rays (uniform steps in ``t``, or a contracted model's
steps in its stepping coordinate through the grid in contracted space,
:mod:`nerf.components.contraction`); docs/decisions.md#nerf-fused-cpu-kernels says why. Each
source is a separate extension, compiled by ``torch.utils.cpp_extension`` with
``-O3 -march=native`` *on the machine that runs it* (so it uses that CPU's vector units, AVX-512
where present), cached per CPU-feature set. When no compiler or ninja is available, or a build
fails, :func:`available` (hash grid) or :func:`march_available` is False and callers use the
reference in :mod:`nerf.components.encodings` or :mod:`nerf.models.fast` (one log line says so).
``NERFLAB_NO_KERNELS=1`` disables the kernels; :func:`prepare` builds them ahead of a timed run.

Positions receive no gradient through the fused encoding (NeRF training does not optimise them);
the table gradient is exact. The marcher returns integers and sample positions (and a contracted
ray's stepping coordinates) equal bit for bit to the reference's (it has no gradient; callers use
the reference where one is needed).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from pipeline.core.machine import cpu_flags

log = logging.getLogger(__name__)


def _cpu_tag() -> str:
    return hashlib.sha256(" ".join(sorted(cpu_flags())).encode()).hexdigest()[:10]


class _Extension:
    """One source in ``csrc/``, built on first use.

    ``module`` stays None where it cannot be built (``error`` says why).
    """

    def __init__(self, name: str, source: str, what: str, extra_cflags: tuple[str, ...] = ()):
        self.name = name  # the extension module's name
        self.source = source  # file in csrc/
        self.what = what  # what it computes, for status lines ("hash grid", "marcher")
        self.extra_cflags = extra_cflags
        self.module = None
        self.tried = False
        self.error: str | None = None

    def load(self):
        if self.tried:
            return self.module
        self.tried = True
        if os.environ.get("NERFLAB_NO_KERNELS"):
            self.error = "disabled by NERFLAB_NO_KERNELS"
            return None
        try:
            from torch.utils.cpp_extension import load

            src = Path(__file__).parent / "csrc" / self.source
            build = (
                Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                / "nerflab"
                / "kernels"
                / f"torch{torch.__version__.replace('+', '_')}-{_cpu_tag()}"
            )
            build.mkdir(parents=True, exist_ok=True)
            self.module = load(
                name=self.name,
                sources=[str(src)],
                build_directory=str(build),
                extra_cflags=["-O3", "-march=native", "-fopenmp", *self.extra_cflags],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception as e:  # no compiler, no ninja, build error: fall back to the reference
            self.error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            log.warning(
                "fused CPU kernels unavailable (%s); using the plain-PyTorch %s",
                self.error,
                self.what,
            )
            self.module = None
        return self.module

    def status(self) -> str:
        return (
            f"fused C++/OpenMP {self.what}"
            if self.load() is not None
            else f"plain PyTorch {self.what} ({self.error})"
        )


_hashgrid = _Extension("nerflab_hashgrid", "hashgrid.cpp", "hash grid")
# No fused multiply-add contraction: the marcher's t and x must round exactly as PyTorch's separate
# ops.
_march = _Extension("nerflab_march", "march.cpp", "marcher", ("-ffp-contract=off",))
MARCH_MAX_RES = 1290  # the marcher's cell indices are int32: res^3 < 2^31
MARCH_MAX_STEPS = 2**24  # |k| up to which a step index is exact as a float32


def available(device: torch.device) -> bool:
    """Whether the fused hash grid runs for tensors on ``device``."""
    return device.type == "cpu" and _hashgrid.load() is not None


def status() -> str:
    """Which hash grid runs (for logs and results files)."""
    return _hashgrid.status()


def march_available(device: torch.device) -> bool:
    """Whether the fused marcher runs for tensors on ``device``."""
    return device.type == "cpu" and _march.load() is not None


def march_status() -> str:
    """Which marcher runs (for logs and results files)."""
    return _march.status()


def prepare(device: torch.device) -> float:
    """Build (or load from the cache) every kernel for ``device`` now; the seconds it took.

    A first use on a new CPU compiles them: callers with a time budget call this before their
    clock starts, so the build is not charged to training."""
    if device.type != "cpu":
        return 0.0
    t0 = time.perf_counter()
    for ext in (_hashgrid, _march):
        ext.load()
    seconds = time.perf_counter() - t0
    if seconds > 1.0:
        log.info(
            "fused kernels ready in %.0f s (built for this CPU; cached for the next runs)", seconds
        )
    return seconds


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, resolutions):
        ctx.save_for_backward(x)
        ctx.shape = table.shape
        ctx.resolutions = resolutions
        return _hashgrid.module.hash_encode_forward(x, table, resolutions)

    @staticmethod
    def backward(ctx, grad_out):
        (x,) = ctx.saved_tensors
        _, t_size, feats = ctx.shape
        grad_table = _hashgrid.module.hash_encode_backward(
            grad_out, x, t_size, feats, ctx.resolutions
        )
        return None, grad_table, None


def hash_encode(x: Tensor, table: Tensor, resolutions: list[int]) -> Tensor:
    """Fused equivalent of :func:`nerf.components.encodings.hash_encode_reference` (float32)."""
    return _HashEncode.apply(x.detach().float().contiguous(), table, list(resolutions))


def march_range(
    o: Tensor,  # [n, 3] float32 ray origins (normalised box units)
    d: Tensor,  # [n, 3] float32 ray directions
    near: Tensor,  # [n, 1] float32 first step's t (before jitter)
    far: Tensor,  # [n, 1] float32 samples need t < far
    u: Tensor,  # [n, 1] float32 jitter, in units of a step
    occupied: Tensor,  # [res^3] bool, OccupancyGrid.occupied
    res: int,
    step: float,
    k0: int,
    k1: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Fused twin of :func:`nerf.components.occupancy._march_range_reference` without ``spacing``.

    Steps ``k0 <= k < k1`` at ``t = near + (k + u) * step`` kept where ``t < far`` and the cell of
    ``o + t * d`` is occupied; ``res <= MARCH_MAX_RES``, ``-MARCH_MAX_STEPS <= k0``,
    ``k1 <= MARCH_MAX_STEPS``. Returns ``(ray [m] int64, k [m] int64, t [m] float32)``, ray-major
    then ``k``, equal bit for bit to the reference's."""
    ext = _march.load()
    if ext is None:
        raise RuntimeError(
            f"the fused marcher is unavailable ({_march.error}); "
            "callers check march_available first"
        )
    return ext.march_range(o, d, near, far, u, occupied, int(res), float(step), int(k0), int(k1))


def march_range_contracted(
    o: Tensor,  # [n, 3] float32 ray origins (normalised box units)
    d: Tensor,  # [n, 3] float32 unit ray directions
    u: Tensor,  # [n, 1] float32 jitter, in units of a step
    # nerf.components.contraction.Spacing (from ray_spacing), float32, every field [n, 1]
    spacing: NamedTuple,
    occupied: Tensor,  # [res^3] bool, OccupancyGrid.occupied (over grid coordinates)
    res: int,
    step: float,
    k0: int,
    k1: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Fused twin of :func:`nerf.components.occupancy._march_range_reference` with ``spacing``.

    Steps ``k0 <= k < k1`` at ``s = u_lo + (k + u) * step`` in the stepping coordinate, kept where
    ``s < u_hi`` and the cell of ``grid_coords(o + t * d)``, ``t = spacing.t_of(s)``, is occupied;
    the same limits as :func:`march_range`. Returns
    ``(ray [m] int64, k [m] int64, t [m] float32, s [m] float32)``, ray-major then ``k``, equal bit
    for bit to the reference's."""
    ext = _march.load()
    if ext is None:
        raise RuntimeError(
            f"the fused marcher is unavailable ({_march.error}); "
            "callers check march_available first"
        )
    return ext.march_range_contracted(
        o,
        d,
        u,
        spacing.p0,
        spacing.p1,
        spacing.r,
        spacing.q,
        spacing.t_lo,
        spacing.t_hi,
        spacing.u_lo,
        spacing.u_hi,
        occupied,
        int(res),
        float(step),
        int(k0),
        int(k1),
    )
