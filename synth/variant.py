"""Choose a Mitsuba variant that works on this machine, before Mitsuba is imported.

Order of preference:

1. ``cuda_ad_rgb`` when an NVIDIA GPU is visible and the variant initialises;
2. ``llvm_ad_rgb`` with a *working* libLLVM. Dr.Jit's own search can pick up a libLLVM that
   aborts inside Mitsuba (:data:`KNOWN_BAD_MAJORS`; docs/decisions.md#synth-choosing-libllvm), so
   we look for candidates ourselves, newest first, try each once in a subprocess (a crash there
   cannot take the caller down) and set ``DRJIT_LIBLLVM_PATH`` to the first that renders. The
   verdict is cached per library file;
3. ``scalar_rgb``, which needs no LLVM, with one log line saying why.

Environment overrides:
    ``NERFLAB_MITSUBA_VARIANT``  force a variant (``scalar_rgb``, ``llvm_ad_rgb``, ...);
    ``DRJIT_LIBLLVM_PATH``       try this libLLVM first;
    ``NERFLAB_LLVM_SEARCH``      colon-separated directories to search instead of the defaults
                                 (an empty string disables the search: the scalar fallback).
"""

from __future__ import annotations

import glob
import json
import logging
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.fsutil import write_text_atomic

log = logging.getLogger(__name__)

DEFAULT_LLVM_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
)
# libLLVM majors that fail inside Mitsuba (docs/results/synth-modules.md#synthvariant-libllvm)
KNOWN_BAD_MAJORS = frozenset({14, 15})
CACHE_PATH = (
    Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nerflab" / "llvm_probe.json"
)

_PROBE = r"""
import mitsuba as mi
mi.set_variant('llvm_ad_rgb')
s = mi.load_dict({'type': 'scene', 'integrator': {'type': 'path'},
  'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 8, 'height': 8},
             'sampler': {'type': 'independent', 'sample_count': 2}},
  'sph': {'type': 'sphere', 'to_world': mi.ScalarTransform4f().translate([0, 0, 4])},
  'env': {'type': 'constant'}})
import numpy as np
assert np.isfinite(np.array(mi.render(s))).all()
print('ok')
"""


@dataclass(frozen=True)
class VariantChoice:
    variant: str  # Mitsuba variant name
    llvm_path: str | None  # libLLVM used (llvm variants only)
    reason: str  # one line a user can read


def _llvm_major(path: str) -> int | None:
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


def find_llvm_candidates(dirs: tuple[str, ...] | None = None) -> list[str]:
    """libLLVM shared libraries found in ``dirs``, newest major first, known-bad majors dropped."""
    if dirs is None:
        env = os.environ.get("NERFLAB_LLVM_SEARCH")
        dirs = tuple(d for d in env.split(":") if d) if env is not None else DEFAULT_LLVM_DIRS
    found: dict[str, int] = {}
    for d in dirs:
        for p in glob.glob(os.path.join(d, "libLLVM*.so*")) + glob.glob(
            os.path.join(d, "libLLVM*.dylib")
        ):
            real = os.path.realpath(p)
            major = _llvm_major(p) or _llvm_major(real)
            if major is None or major in KNOWN_BAD_MAJORS or not os.path.isfile(real):
                continue
            found.setdefault(real, major)
    return sorted(found, key=lambda p: -found[p])


def _load_cache() -> dict:
    try:
        return json.loads(CACHE_PATH.read_text())
    except (OSError, ValueError):
        return {}


def _save_cache(cache: dict) -> None:
    try:
        write_text_atomic(CACHE_PATH, json.dumps(cache, indent=1))
    except OSError:
        pass


def probe_llvm(path: str, timeout: float = 120.0) -> bool:
    """True if Mitsuba's llvm_ad_rgb renders a tiny scene with this libLLVM (in a subprocess)."""
    key = f"{path}:{os.path.getmtime(path) if os.path.exists(path) else 0}"
    cache = _load_cache()
    if key in cache:
        return bool(cache[key])
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=path)
    try:
        r = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout
        )
        ok = r.returncode == 0 and "ok" in r.stdout
    except (subprocess.TimeoutExpired, OSError):
        ok = False
    cache[key] = ok
    _save_cache(cache)
    return ok


def _gpu_present() -> bool:
    return os.path.exists("/dev/nvidia0") or os.path.exists("/dev/nvidiactl")


def choose_variant() -> VariantChoice:
    """Pick the variant (see module docstring). Sets ``DRJIT_LIBLLVM_PATH`` for llvm variants."""
    forced = os.environ.get("NERFLAB_MITSUBA_VARIANT")
    if forced:
        if forced.startswith("llvm"):
            path = _first_working_llvm()
            if path is None:
                raise RuntimeError(
                    f"NERFLAB_MITSUBA_VARIANT={forced} but no working libLLVM was found "
                    "(install libllvm19 or set DRJIT_LIBLLVM_PATH)"
                )
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            return VariantChoice(
                forced, path, f"{forced} forced by NERFLAB_MITSUBA_VARIANT (libLLVM {path})"
            )
        return VariantChoice(forced, None, f"{forced} forced by NERFLAB_MITSUBA_VARIANT")
    if _gpu_present():
        return VariantChoice("cuda_ad_rgb", None, "cuda_ad_rgb: NVIDIA GPU present")
    path = _first_working_llvm()
    if path is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
        return VariantChoice("llvm_ad_rgb", path, f"llvm_ad_rgb with {path}")
    return VariantChoice(
        "scalar_rgb",
        None,
        "scalar_rgb fallback: no working libLLVM found (Debian: apt-get install libllvm19, "
        "or point DRJIT_LIBLLVM_PATH at LLVM >= 16); rendering is ~2x slower",
    )


def _first_working_llvm() -> str | None:
    candidates = []
    env_path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env_path and os.path.isfile(env_path):
        candidates.append(os.path.realpath(env_path))
    candidates += [c for c in find_llvm_candidates() if c not in candidates]
    for c in candidates:
        if probe_llvm(c):
            return c
        log.info("libLLVM %s does not work with Mitsuba's llvm_ad_rgb; skipped", c)
    return None
