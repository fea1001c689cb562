"""Fused kernels, built at install time or on first use with the machine's C++ compiler.

``csrc/hashgrid.cpp`` computes the hash-grid encoding in one OpenMP pass over the points;
``csrc/march.cpp`` marches rays through the occupancy grid, counting each ray's samples and then
filling them, in two OpenMP passes over the rays (uniform steps in ``t``, or a contracted model's
steps in its stepping coordinate through the grid in contracted space,
:mod:`nerf.components.contraction`); docs/decisions.md#nerf-fused-cpu-kernels says why. Each
source is a separate extension, compiled by ``torch.utils.cpp_extension`` with
``-O3 -march=native`` *on the machine that runs it* (so it uses that CPU's vector units). A module
built at install time (setup.py) is loaded where :data:`PREBUILT_FILE` shows it built for this
torch, Python, CPU and source (:func:`prebuilt_key`); otherwise it is built on first use, in a
cache directory keyed by everything that enters its command lines (:func:`build_inputs`,
:func:`build_directory`), so environments never rebuild each other's. When no compiler or ninja
is available, or a build fails, :func:`available` (hash grid) or :func:`march_available` is
False and callers use the reference in :mod:`nerf.components.encodings` or
:mod:`nerf.models.fast` (one log line says so). ``NERFLAB_NO_KERNELS=1`` disables the kernels;
:func:`prepare` loads or builds them ahead of a timed run and logs where they came from.

Positions receive no gradient through the fused encoding (NeRF training does not optimise them);
the table gradient is exact. The marcher returns integers and sample positions (and a contracted
ray's stepping coordinates) equal bit for bit to the reference's (it has no gradient; callers use
the reference where one is needed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import importlib
import json
import logging
import os
import shutil
import sys
import sysconfig
import time
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, TypeVar

import torch
from torch import Tensor

from pipeline.core.fsutil import describe_owner, lock_owner_record, write_json_atomic
from pipeline.core.machine import cpu_flags

log = logging.getLogger(__name__)

T = TypeVar("T")
BUILD_LOCK = "build.lock"  # our flock, in the build directory; held while a process builds there
TORCH_LOCK = "lock"  # torch.utils.cpp_extension's lock file (FileBaton), in the same directory
QUIET_WAIT_S = 1.0  # a wait for another process's build is logged after this many seconds
INPUTS_FILE = "inputs.json"  # the BuildInputs a directory was keyed by, for a human reader
# beside this module: {name: prebuilt_key(...)} of the modules setup.py built at install time
PREBUILT_FILE = "prebuilt.json"
PREBUILT_DIR = Path(__file__).parent  # where they are installed (the package nerf.kernels)


@dataclasses.dataclass(frozen=True)
class BuildInputs:
    """Everything that enters one extension's compile and link commands, as strings.

    ninja rebuilds an object when its command line changes, so two processes may share a build
    directory exactly when these are equal: a second virtual environment, a clone elsewhere or a
    venv reached through a symbolic link differ in their paths and get directories of their own.
    """

    name: str  # the extension module's name (-DTORCH_EXTENSION_NAME)
    source: str  # absolute path of the source, as build.ninja names it
    source_sha256: str  # its contents
    torch_version: str  # torch.__version__ (its fixed flags, -std=, -fPIC, the libraries linked)
    include_dirs: tuple[str, ...]  # -isystem: torch's headers, then Python.h's directory
    library_dir: str  # -L: torch's libraries
    compiler: str  # $CXX or c++, as the command line names it
    compiler_path: str  # the file it resolves to on $PATH ("" where none)
    cflags: tuple[str, ...]  # our extra compile flags
    ldflags: tuple[str, ...]  # our extra link flags
    cpu_features: str  # hash of the CPU's feature flags, which -march=native reads
    python: str  # the interpreter's version (the ABI the module is linked for)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cpu_tag() -> str:
    return hashlib.sha256(" ".join(sorted(cpu_flags())).encode()).hexdigest()[:10]


def build_inputs(
    name: str, source: Path, cflags: tuple[str, ...], ldflags: tuple[str, ...]
) -> BuildInputs:
    """The :class:`BuildInputs` of extension ``name`` built from ``source`` in this process.

    Read the way ``torch.utils.cpp_extension`` reads them (its include and library paths,
    ``sysconfig``'s include path of Python, ``$CXX``), so a change of any of them changes the key.
    Raises OSError where ``source`` cannot be read."""
    from torch.utils import cpp_extension

    compiler = cpp_extension.get_cxx_compiler()
    found = shutil.which(compiler)
    py_include = sysconfig.get_path("include", scheme="nt" if os.name == "nt" else "posix_prefix")
    return BuildInputs(
        name=name,
        source=os.path.abspath(source),
        source_sha256=_sha256(source),
        torch_version=torch.__version__,
        include_dirs=(*cpp_extension.include_paths("cpu"), *([py_include] if py_include else [])),
        library_dir=cpp_extension.TORCH_LIB_PATH,
        compiler=compiler,
        compiler_path=os.path.realpath(found) if found else "",
        cflags=tuple(cflags),
        ldflags=tuple(ldflags),
        cpu_features=_cpu_tag(),
        python=sys.version,
    )


def build_key(inputs: BuildInputs) -> str:
    """12 hex digits of a SHA-256 of every field of ``inputs``: equal inputs give equal keys (in
    any process, on any day); a change of any field gives another key."""
    blob = json.dumps(dataclasses.asdict(inputs), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/nerflab/kernels`` (``~/.cache/...`` where the variable is unset)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nerflab" / "kernels"


def build_directory(root: Path, inputs: BuildInputs) -> Path:
    """``root/NAME-torchVERSION-KEY``: one directory per extension and per :func:`build_key`.

    Each extension has its own (so its own build.ninja); the version is there for a human."""
    version = inputs.torch_version.replace("+", "_")
    return root / f"{inputs.name}-torch{version}-{build_key(inputs)}"


def prebuilt_key(
    name: str, source: Path, cflags: tuple[str, ...], ldflags: tuple[str, ...]
) -> dict:
    """What a module built ahead of time must have been built for to load in this process.

    The torch release (its C++ ABI), the interpreter (the Python ABI), the CPU's feature flags
    (``-march=native`` code may not run elsewhere), the source's contents and our flags; paths do
    not enter (a wheel is built in a temporary directory). Raises OSError where ``source`` cannot
    be read."""
    return {
        "name": name,
        "source_sha256": _sha256(source),
        "torch_version": torch.__version__,
        "python": sys.version,
        "cpu_features": _cpu_tag(),
        "cflags": list(cflags),
        "ldflags": list(ldflags),
    }


def prebuilt_mismatch(recorded: dict | None, wanted: dict) -> str | None:
    """Why a module recorded as ``recorded`` (a :func:`prebuilt_key`, None where none was built)
    cannot stand for ``wanted``, in words; None where it can."""
    if recorded is None:
        return "none was built at install time"
    for field in ("torch_version", "python", "cpu_features", "source_sha256", "cflags", "ldflags"):
        if recorded.get(field) != wanted[field]:
            return f"built for {field} {recorded.get(field)!r}, this process has {wanted[field]!r}"
    return None


def read_prebuilt(path: Path) -> dict:
    """The ``{name: prebuilt_key}`` record of ``path``; empty where it is absent or unreadable."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def _import_prebuilt(name: str):
    """The module ``nerf.kernels.NAME`` (raises ImportError where it is absent or cannot load)."""
    return importlib.import_module(f"{__package__}.{name}")


def _holder(fd: int) -> str:
    try:
        record = json.loads(os.pread(fd, 1 << 16, 0).decode() or "null")
    except (OSError, ValueError):
        record = None
    return describe_owner(record if isinstance(record, dict) else None)


@contextlib.contextmanager
def _build_lock(directory: Path, what: str) -> Iterator[bool]:
    """Hold the flock of ``directory/BUILD_LOCK`` for the block, waiting for a holder (with one
    log line naming it and the directory); yields False where the file system has no flock."""
    fd = os.open(directory / BUILD_LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
    try:
        exclusive = _flock(fd, directory, what)
        if exclusive:
            os.ftruncate(fd, 0)
            record = lock_owner_record(f"fused {what} build")
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        yield exclusive
        if exclusive:
            os.ftruncate(fd, 0)  # a waiter that gets it next never names us
    finally:
        os.close(fd)  # the flock goes with it; the file stays (a waiter may hold it open)


def _flock(fd: int, directory: Path, what: str) -> bool:
    """Take the flock of ``fd``, logging one line where another process holds it for longer than
    :data:`QUIET_WAIT_S` (loading a built module takes less); False where the file system has no
    flock (some network file systems)."""
    deadline = time.monotonic() + QUIET_WAIT_S
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        log.warning(
            "waiting for another process's build of the fused %s in %s: %s",
            what,
            directory,
            _holder(fd),
        )
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError as e:
        log.debug("%s: no flock (%s); relying on torch's lock file", directory, e.strerror)
        return False
    return True


def locked_build(directory: Path, what: str, build: Callable[[], T]) -> T:
    """``build()`` while this process alone builds in ``directory`` (made as needed).

    A process that finds another building there logs one line (the directory, the holder) and
    waits for it, then loads what it built. The kernel drops a flock when its holder dies, so a
    killed build never blocks the next one: the lock file ``torch.utils.cpp_extension`` leaves
    behind then (which would make it wait forever) is removed, with a log line."""
    directory.mkdir(parents=True, exist_ok=True)
    with _build_lock(directory, what) as exclusive:
        torch_lock = directory / TORCH_LOCK
        if exclusive and torch_lock.exists():
            log.warning("%s: removing the lock file of an interrupted build", torch_lock)
            torch_lock.unlink()
        elif torch_lock.exists():
            log.warning(
                "waiting for another process's build of the fused %s in %s (lock file %s)",
                what,
                directory,
                torch_lock,
            )
        return build()


def _compile(inputs: BuildInputs, directory: Path):
    """Build (or load, where ninja finds it up to date) ``inputs`` in ``directory``."""
    from torch.utils.cpp_extension import load

    if not (directory / INPUTS_FILE).exists():
        write_json_atomic(directory / INPUTS_FILE, dataclasses.asdict(inputs))
    return load(
        name=inputs.name,
        sources=[inputs.source],
        build_directory=str(directory),
        extra_cflags=list(inputs.cflags),
        extra_ldflags=list(inputs.ldflags),
        verbose=False,
    )


class _Extension:
    """One source in ``csrc/``: the module built at install time, else built on first use.

    ``module`` stays None where it cannot be built (``error`` says why); ``origin`` says where a
    loaded one came from.
    """

    def __init__(self, name: str, source: str, what: str, extra_cflags: tuple[str, ...] = ()):
        self.name = name  # the extension module's name
        self.source = source  # file in csrc/
        self.what = what  # what it computes, for status lines ("hash grid", "marcher")
        self.cflags = ("-O3", "-march=native", "-fopenmp", *extra_cflags)
        self.ldflags = ("-fopenmp",)
        self.module = None
        self.tried = False
        self.error: str | None = None
        self.origin = ""  # "built at install time", or the cache directory it was built in

    def load(self):
        if self.tried:
            return self.module
        self.tried = True
        if os.environ.get("NERFLAB_NO_KERNELS"):
            self.error = "disabled by NERFLAB_NO_KERNELS"
            return None
        src = Path(__file__).parent / "csrc" / self.source
        self.module = self.load_prebuilt(src)
        if self.module is not None:
            self.origin = "built at install time"
            return self.module
        try:
            inputs = build_inputs(self.name, src, self.cflags, self.ldflags)
            directory = build_directory(cache_root(), inputs)
            self.module = locked_build(directory, self.what, lambda: _compile(inputs, directory))
            self.origin = f"built on first use in {directory}"
        except Exception as e:  # no compiler, no ninja, build error: fall back to the reference
            self.error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            log.warning(
                "fused CPU kernels unavailable (%s); using the plain-PyTorch %s",
                self.error,
                self.what,
            )
            self.module = None
        return self.module

    def load_prebuilt(self, src: Path):
        """The module ``nerf.kernels.NAME`` built at install time, where :data:`PREBUILT_FILE`
        records it built for this process (:func:`prebuilt_mismatch`) and it imports; else None,
        with a log line where one was built but cannot be used."""
        record = read_prebuilt(PREBUILT_DIR / PREBUILT_FILE).get(self.name)
        try:
            why = prebuilt_mismatch(record, prebuilt_key(self.name, src, self.cflags, self.ldflags))
        except OSError as e:
            why = f"{src}: {e.strerror}"
        if why is None:
            try:
                return _import_prebuilt(self.name)
            except ImportError as e:
                why = f"it does not import ({e})"
        log_at = log.debug if record is None else log.info
        log_at("%s from the install not used (%s): building it for this process", self.name, why)
        return None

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
EXTENSIONS = (_hashgrid, _march)  # what setup.py builds at install time, with the same flags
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
    for ext in EXTENSIONS:
        ext.load()
    seconds = time.perf_counter() - t0
    log.info("kernels: %s (%.0f s)", origins(), seconds)
    return seconds


def origins() -> str:
    """Which hash grid and marcher run and where each came from, in one line (for logs).

    ``fused C++/OpenMP hash grid, built at install time; ...``; the plain-PyTorch status where
    one is unavailable."""
    return "; ".join(
        f"{ext.status()}, {ext.origin}" if ext.load() is not None else ext.status()
        for ext in EXTENSIONS
    )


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
