"""nerf.kernels.extensions: the JIT cache of the fused kernels, without compiling anything.

A build directory is keyed by everything that enters the compiler's command lines, one per
extension, so environments never rebuild each other's objects; a process that waits for another's
build says so; a killed build never blocks the next. ``torch.utils.cpp_extension.load`` (or our
``_compile``) is replaced by a fake that records its build directory.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import time
from pathlib import Path

import pytest
from torch.utils import cpp_extension

from nerf.kernels import extensions as kernels

LOGGER = "nerf.kernels.extensions"
CSRC = Path(kernels.__file__).parent / "csrc"
BASE = kernels.BuildInputs(
    name="nerflab_march",
    source="/env/a/nerf/kernels/csrc/march.cpp",
    source_sha256="0" * 64,
    torch_version="2.13.0+cpu",
    include_dirs=("/env/a/torch/include", "/usr/include/python3.11"),
    library_dir="/env/a/torch/lib",
    compiler="c++",
    compiler_path="/usr/bin/g++-12",
    cflags=("-O3", "-march=native"),
    ldflags=("-fopenmp",),
    cpu_features="e9d920466d",
    python="3.11.7",
)
# One change per field: each is something that two environments (or two clones) can differ in.
CHANGES = {
    "name": "nerflab_hashgrid",
    "source": "/env/b/nerf/kernels/csrc/march.cpp",
    "source_sha256": "1" * 64,
    "torch_version": "2.14.0+cpu",
    "include_dirs": ("/env/b/torch/include", "/usr/include/python3.11"),
    "library_dir": "/env/b/torch/lib",
    "compiler": "clang++",
    "compiler_path": "/usr/bin/g++-13",
    "cflags": ("-O2", "-march=native"),
    "ldflags": ("-fopenmp", "-lm"),
    "cpu_features": "0123456789",
    "python": "3.12.1",
}

HOLD = """
import sys, time
from pathlib import Path
from nerf.kernels.extensions import TORCH_LOCK, locked_build
d = Path(sys.argv[1])
def build():
    (d / TORCH_LOCK).touch()  # as torch.utils.cpp_extension does while it builds
    print("building", flush=True)
    time.sleep(float(sys.argv[2]))
    (d / TORCH_LOCK).unlink()
    (d / "built").touch()
locked_build(d, "marcher", build)
"""


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A fresh kernel cache under ``tmp_path`` (``$XDG_CACHE_HOME``), kernels enabled."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("NERFLAB_NO_KERNELS", raising=False)
    return tmp_path / "nerflab" / "kernels"


@pytest.fixture
def fake_torch_load(monkeypatch) -> list[Path]:
    """``torch.utils.cpp_extension.load`` records its build directory and returns its name."""
    dirs: list[Path] = []

    def load(name, sources, build_directory, **_):
        assert Path(build_directory).is_dir() and Path(sources[0]).is_file()
        dirs.append(Path(build_directory))
        return name

    monkeypatch.setattr(cpp_extension, "load", load)
    return dirs


def _march() -> kernels._Extension:
    return kernels._Extension("nerflab_march", "march.cpp", "marcher", ("-ffp-contract=off",))


def _hashgrid() -> kernels._Extension:
    return kernels._Extension("nerflab_hashgrid", "hashgrid.cpp", "hash grid")


def _directory(ext: kernels._Extension) -> Path:
    inputs = kernels.build_inputs(ext.name, CSRC / ext.source, ext.cflags, ext.ldflags)
    return kernels.build_directory(kernels.cache_root(), inputs)


def test_equal_inputs_give_equal_keys():
    assert kernels.build_key(BASE) == kernels.build_key(dataclasses.replace(BASE))
    assert len(kernels.build_key(BASE)) == 12
    assert kernels.build_directory(Path("/c"), BASE) == Path(
        f"/c/nerflab_march-torch2.13.0_cpu-{kernels.build_key(BASE)}"
    )


@pytest.mark.parametrize("field", sorted(CHANGES))
def test_every_input_of_the_command_line_changes_the_key(field):
    assert {f.name for f in dataclasses.fields(kernels.BuildInputs)} == set(CHANGES)
    changed = dataclasses.replace(BASE, **{field: CHANGES[field]})
    assert kernels.build_key(changed) != kernels.build_key(BASE)


def test_the_inputs_are_the_ones_torch_puts_on_the_command_line(cache):
    ext = _march()
    got = kernels.build_inputs(ext.name, CSRC / ext.source, ext.cflags, ext.ldflags)
    assert got.source == str(CSRC / "march.cpp") and got.library_dir == cpp_extension.TORCH_LIB_PATH
    assert got.include_dirs[:2] == tuple(cpp_extension.include_paths("cpu"))
    assert (Path(got.include_dirs[-1]) / "Python.h").exists() or len(got.include_dirs) == 2
    assert "-ffp-contract=off" in got.cflags and got.compiler == cpp_extension.get_cxx_compiler()


def test_each_extension_builds_in_its_own_directory(cache, fake_torch_load):
    """Before: both shared ``torchVER-CPU`` (and one build.ninja)."""
    assert _march().load() == "nerflab_march" and _hashgrid().load() == "nerflab_hashgrid"
    march_dir, hashgrid_dir = fake_torch_load
    assert march_dir != hashgrid_dir and march_dir.parent == hashgrid_dir.parent == cache
    assert march_dir.name.startswith("nerflab_march-torch")
    assert hashgrid_dir.name.startswith("nerflab_hashgrid-torch")
    assert (march_dir / kernels.INPUTS_FILE).exists()  # what the key covers, for a human


def test_another_environment_builds_elsewhere_and_this_one_in_the_same_place(
    cache, fake_torch_load, monkeypatch
):
    """Before: a second venv with the same torch (other ``-isystem`` paths) shared the directory,
    and each use from the other environment rebuilt the marcher (40-50 s)."""
    _march().load()
    _march().load()  # a second process of the same environment
    other = "/elsewhere/.venv/lib/python3.11/site-packages/torch"
    monkeypatch.setattr(
        cpp_extension, "include_paths", lambda *_: [f"{other}/include", f"{other}/include/x"]
    )
    monkeypatch.setattr(cpp_extension, "TORCH_LIB_PATH", f"{other}/lib")
    _march().load()
    here, again, elsewhere = fake_torch_load
    assert here == again and elsewhere != here and elsewhere.parent == cache


def test_a_process_waiting_for_another_build_says_so_then_loads_it(
    cache, child, caplog, monkeypatch
):
    """Before: torch's lock file made the second process wait in silence (277 s, once)."""
    directory = _directory(_march())
    directory.mkdir(parents=True)
    holder = child(HOLD, directory, kernels.QUIET_WAIT_S + 1.0)
    assert holder.ready() == "building"
    monkeypatch.setattr(kernels, "_compile", lambda inputs, d: (d / "built").exists() and "loaded")
    caplog.set_level(logging.INFO, logger=LOGGER)
    t0 = time.monotonic()
    assert _march().load() == "loaded"  # what the other process built, after it finished
    assert time.monotonic() - t0 > kernels.QUIET_WAIT_S
    waits = [r.getMessage() for r in caplog.records if "waiting for another" in r.getMessage()]
    assert len(waits) == 1, caplog.text
    assert f"build of the fused marcher in {directory}: pid {holder.pid} " in waits[0]
    holder.finish()
    assert not (directory / kernels.TORCH_LOCK).exists()


def test_a_build_killed_midway_does_not_block_the_next_one(cache, child, caplog, monkeypatch):
    """Before: torch's lock file of a killed build made every later process wait forever."""
    directory = _directory(_march())
    directory.mkdir(parents=True)
    holder = child(HOLD, directory, 60)
    assert holder.ready() == "building"
    holder.kill9()
    assert (directory / kernels.TORCH_LOCK).exists()
    monkeypatch.setattr(kernels, "_compile", lambda inputs, d: "built")
    caplog.set_level(logging.INFO, logger=LOGGER)
    t0 = time.monotonic()
    assert _march().load() == "built" and time.monotonic() - t0 < 5
    assert not (directory / kernels.TORCH_LOCK).exists()
    assert "removing the lock file of an interrupted build" in caplog.text
    assert "waiting for another" not in caplog.text


def test_without_flock_torchs_lock_file_is_named_while_it_waits(cache, caplog, monkeypatch):
    directory = _directory(_march())
    directory.mkdir(parents=True)
    (directory / kernels.TORCH_LOCK).touch()  # another process's build, as far as we can tell

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(kernels.fcntl, "flock", no_flock)
    monkeypatch.setattr(kernels, "_compile", lambda inputs, d: "built")
    caplog.set_level(logging.INFO, logger=LOGGER)
    assert _march().load() == "built"
    assert (directory / kernels.TORCH_LOCK).exists()  # not ours to remove without a flock
    assert f"waiting for another process's build of the fused marcher in {directory}" in caplog.text


def test_a_failed_build_still_falls_back_to_plain_pytorch(cache, caplog, monkeypatch):
    def fails(inputs, d):
        raise RuntimeError("Error building extension 'nerflab_march'\nlong compiler output")

    monkeypatch.setattr(kernels, "_compile", fails)
    ext = _march()
    assert ext.load() is None
    assert ext.status() == (
        "plain PyTorch marcher (RuntimeError: Error building extension 'nerflab_march')"
    )
    assert "using the plain-PyTorch marcher" in caplog.text


def test_an_unwritable_cache_still_falls_back_to_plain_pytorch(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("not a directory")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))
    monkeypatch.delenv("NERFLAB_NO_KERNELS", raising=False)
    ext = _march()
    assert ext.load() is None and ext.status().startswith("plain PyTorch marcher (")
