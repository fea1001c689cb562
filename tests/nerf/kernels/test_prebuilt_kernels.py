"""nerf.kernels.extensions: a module built at install time is loaded first, and only where it was
built for this process (torch, Python, CPU, source, flags); else the first-use build runs.

Nothing is compiled: the record (``prebuilt.json``) is written by the test, the import of the
prebuilt module and the first-use build are replaced by fakes that say which one ran.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch

from nerf.kernels import extensions as kernels

CSRC = Path(kernels.__file__).parent / "csrc"


def _march() -> kernels._Extension:
    return kernels._Extension("nerflab_march", "march.cpp", "marcher", ("-ffp-contract=off",))


def _key(ext: kernels._Extension) -> dict:
    return kernels.prebuilt_key(ext.name, CSRC / ext.source, ext.cflags, ext.ldflags)


@pytest.fixture
def installed(tmp_path, monkeypatch) -> Path:
    """An install folder (``PREBUILT_DIR``) with no record yet; the prebuilt import and the
    first-use build are fakes returning "prebuilt" and "first use"."""
    monkeypatch.setattr(kernels, "PREBUILT_DIR", tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("NERFLAB_NO_KERNELS", raising=False)
    monkeypatch.setattr(kernels, "_import_prebuilt", lambda name: "prebuilt")
    monkeypatch.setattr(kernels, "_compile", lambda inputs, directory: "first use")
    return tmp_path


def _record(folder: Path, **entries: dict) -> None:
    (folder / kernels.PREBUILT_FILE).write_text(json.dumps(entries))


def test_a_module_built_for_this_process_is_loaded_without_a_build(installed):
    ext = _march()
    _record(installed, nerflab_march=_key(ext))
    assert ext.load() == "prebuilt" and ext.origin == "built at install time"
    assert not (installed / "cache").exists()


@pytest.mark.parametrize(
    "field, value",
    [
        ("torch_version", "2.99.0+cpu"),
        ("python", "3.12.1"),
        ("cpu_features", "0123456789"),  # another CPU: -march=native code may not run here
        ("source_sha256", "0" * 64),  # the source changed since the install
        ("cflags", ["-O2"]),
    ],
)
def test_a_module_built_for_something_else_is_rebuilt_and_says_why(installed, field, value, caplog):
    ext = _march()
    _record(installed, nerflab_march={**_key(ext), field: value})
    with caplog.at_level(logging.INFO, logger="nerf.kernels.extensions"):
        assert ext.load() == "first use"
    assert ext.origin.startswith("built on first use in ")
    assert f"nerflab_march from the install not used (built for {field} " in caplog.text


def test_a_module_that_does_not_import_falls_back_to_the_first_use_build(
    installed, monkeypatch, caplog
):
    def broken(name):
        raise ImportError(f"{name}.so: undefined symbol")

    monkeypatch.setattr(kernels, "_import_prebuilt", broken)
    ext = _march()
    _record(installed, nerflab_march=_key(ext))
    with caplog.at_level(logging.INFO, logger="nerf.kernels.extensions"):
        assert ext.load() == "first use"
    assert "it does not import (nerflab_march.so: undefined symbol)" in caplog.text


def test_no_record_is_the_checkouts_normal_case_and_logs_nothing_above_debug(installed, caplog):
    (installed / kernels.PREBUILT_FILE).write_text("not json")  # unreadable counts as none
    ext = _march()
    with caplog.at_level(logging.INFO, logger="nerf.kernels.extensions"):
        assert ext.load() == "first use"
    assert caplog.text == ""


def test_the_mismatch_names_the_first_field_that_differs():
    key = _key(_march())
    assert kernels.prebuilt_mismatch(key, key) is None
    assert kernels.prebuilt_mismatch(None, key) == "none was built at install time"
    other = {**key, "torch_version": "2.2.0"}
    assert kernels.prebuilt_mismatch(other, key) == (
        f"built for torch_version '2.2.0', this process has {key['torch_version']!r}"
    )


def test_prepare_logs_where_each_kernel_came_from(installed, monkeypatch, caplog):
    exts = (_march(), kernels._Extension("nerflab_hashgrid", "hashgrid.cpp", "hash grid"))
    monkeypatch.setattr(kernels, "EXTENSIONS", exts)
    _record(installed, nerflab_march=_key(exts[0]))
    with caplog.at_level(logging.INFO, logger="nerf.kernels.extensions"):
        kernels.prepare(torch.device("cpu"))
    assert "kernels: fused C++/OpenMP marcher, built at install time; " in caplog.text
    assert "fused C++/OpenMP hash grid, built on first use in " in caplog.text
