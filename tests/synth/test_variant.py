"""Mitsuba variant selection: a working libLLVM is found, a broken one is skipped,
scalar is the fallback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth import variant
from synth.dataset import RenderConfig, make_renderer, prepare
from tests.helpers import synth_argv

REPO = Path(__file__).resolve().parents[2]


def _env(**extra):
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DRJIT_LIBLLVM_PATH", "NERFLAB_MITSUBA_VARIANT")
    }
    env.update(extra)
    env["PYTHONPATH"] = str(REPO)
    return env


def test_candidates_newest_first_and_known_bad_skipped(tmp_path):
    for name in (
        "libLLVM-15.so",
        "libLLVM-14.so.1",
        "libLLVM.so.19.1",
        "libLLVM-17.so",
        "libLLVM-foo.so",
    ):
        (tmp_path / name).write_bytes(b"")
    found = [Path(p).name for p in variant.find_llvm_candidates((str(tmp_path),))]
    assert found == ["libLLVM.so.19.1", "libLLVM-17.so"]


def test_fallback_to_scalar_without_llvm(tmp_path):
    code = (
        "from synth.variant import choose_variant; c = choose_variant(); "
        "print(c.variant); print(c.reason)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        env=_env(NERFLAB_LLVM_SEARCH="", XDG_CACHE_HOME=str(tmp_path)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "scalar_rgb"
    assert "libllvm19" in lines[1]


def test_synth_cli_runs_on_the_scalar_fallback(tmp_path):
    """End to end with no LLVM available: a dataset, and one clear log line saying why."""
    out = tmp_path / "ds"
    r = subprocess.run(
        [sys.executable, "-m", *synth_argv("default", out, res=16, views=3, spp=4)],
        env=_env(NERFLAB_LLVM_SEARCH="", XDG_CACHE_HOME=str(tmp_path)),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    fallback_lines = [ln for ln in r.stderr.splitlines() if "scalar_rgb fallback" in ln]
    assert len(fallback_lines) == 1
    import json

    meta = json.loads((out / "meta.json").read_text())
    assert meta["renderer"]["variant"] == "scalar_rgb"


def _crashing_library(tmp_path: Path) -> Path:
    """A shared library named like LLVM that aborts the process as soon as it is loaded."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build a crashing library")
    src = tmp_path / "crash.c"
    src.write_text(
        "#include <stdlib.h>\n__attribute__((constructor)) static void crash(void) { abort(); }\n"
    )
    lib = tmp_path / "libLLVM.so.99"
    subprocess.run(
        [cc, "-shared", "-fPIC", str(src), "-o", str(lib)], check=True, capture_output=True
    )
    return lib


def test_probe_rejects_a_crashing_llvm(tmp_path, monkeypatch):
    monkeypatch.setattr(variant, "CACHE_PATH", tmp_path / "probe.json")
    assert variant.probe_llvm(str(_crashing_library(tmp_path))) is False
    not_a_library = tmp_path / "libLLVM.so.98"
    not_a_library.write_bytes(b"not an ELF file")
    assert variant.probe_llvm(str(not_a_library)) is False


def test_choose_variant_skips_a_crashing_llvm_for_scalar(tmp_path):
    lib = _crashing_library(tmp_path)
    assert [Path(c).name for c in variant.find_llvm_candidates((str(lib.parent),))] == [
        lib.name
    ]  # it is tried
    code = "from synth.variant import choose_variant; c = choose_variant(); print(c.variant)"
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=240,
        env=_env(NERFLAB_LLVM_SEARCH=str(lib.parent), XDG_CACHE_HOME=str(tmp_path / "cache")),
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["scalar_rgb"]


def _llvm_choice():
    path = variant._first_working_llvm()
    if path is None:
        pytest.skip("no working libLLVM on this machine")
    return variant.VariantChoice("llvm_ad_rgb", path, "test")


def test_llvm_and_scalar_agree_up_to_monte_carlo_noise(tmp_path):
    llvm = _llvm_choice()
    scalar = variant.VariantChoice("scalar_rgb", None, "test")
    prepared = prepare("default", RenderConfig(res=32, views=2, spp=128))
    pose = prepared.poses[0]
    imgs, gts = {}, {}
    for choice in (llvm, scalar):
        sub = tmp_path / choice.variant
        sub.mkdir()
        r = make_renderer(prepared, sub, choice=choice)
        assert r.variant == choice.variant
        imgs[choice.variant] = np.stack([r.render(pose, seed=s) for s in (0, 1)])
        gts[choice.variant] = r.ground_truth(pose)
    a, b = imgs["llvm_ad_rgb"], imgs["scalar_rgb"]
    # Noise level from two seeds of the same variant; the variants differ by about that, not more.
    noise = np.abs(a[0] - a[1]).mean()
    assert noise > 0
    assert np.abs(a.mean(0) - b.mean(0)).mean() < 1.5 * noise
    assert abs(a[..., :3].mean() - b[..., :3].mean()) < 0.01 * a[..., :3].mean() + 1e-4
    np.testing.assert_array_equal(gts["llvm_ad_rgb"].mask, gts["scalar_rgb"].mask)
    np.testing.assert_allclose(gts["llvm_ad_rgb"].z_depth, gts["scalar_rgb"].z_depth, atol=1e-4)
