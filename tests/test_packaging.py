"""The install without make: what the wheel and the sdist carry, the metadata, the kernels built at
install time (loaded without a first-use build), and a batch without the ray extra.

The wheel and sdist are built from a copy of the files git would commit (tracked, or untracked and
not ignored), so they prove what a fresh clone gives, with no build folder left in the checkout.
"""

from __future__ import annotations

import email
import json
import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

from pipeline.orchestrate import jobs
from synth.scene import tomllib
from tests.test_layers import ROOT

DATA = ("nerf/kernels/csrc/hashgrid.cpp", "nerf/kernels/csrc/march.cpp")
BASELINES = "pipeline/benchmarks/baselines.json"


def _clone_files(dst: Path) -> Path:
    """Copy into ``dst`` what a commit of the checkout would hold; returns ``dst``."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for rel in filter(None, (p.decode() for p in listed)):
        src = ROOT / rel
        if src.is_file():  # a file deleted but not yet committed is listed too
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            (dst / rel).write_bytes(src.read_bytes())
    return dst


def _wheel(src: Path, out: Path, build_kernels: bool) -> Path:
    """``pip wheel`` of ``src`` with this interpreter's torch (no isolated build); the wheel."""
    env = {**os.environ, "NERFLAB_BUILD_KERNELS": "1" if build_kernels else "0"}
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    subprocess.run([*cmd, "-w", str(out), str(src)], check=True, env=env, capture_output=True)
    (wheel,) = out.glob("nerflab-*.whl")
    return wheel


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    return _clone_files(tmp_path_factory.mktemp("clone"))


@pytest.fixture(scope="module")
def plain_wheel(clone, tmp_path_factory) -> Path:
    """The wheel of an isolated build (no torch there, so no kernels built): sources only."""
    return _wheel(clone, tmp_path_factory.mktemp("dist"), build_kernels=False)


def test_the_wheel_carries_the_kernel_sources_and_the_baselines(plain_wheel, clone):
    names = set(zipfile.ZipFile(plain_wheel).namelist())
    assert {*DATA, BASELINES} <= names
    # every file of the packages, not only .py ones (a new data file needs package-data)
    packaged = {
        str(p.relative_to(clone))
        for pkg in ("synth", "nerf", "pipeline")
        for p in (clone / pkg).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }
    assert packaged - names == set()
    assert plain_wheel.name.endswith("-py3-none-any.whl")  # no kernels built: nothing compiled


def test_the_metadata_has_an_spdx_license_and_the_extras(plain_wheel):
    with zipfile.ZipFile(plain_wheel) as z:
        meta_name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        meta = email.message_from_bytes(z.read(meta_name))
    assert meta["License-Expression"] == "MIT"
    assert {"dev", "ray", "view"} <= set(meta.get_all("Provides-Extra"))
    requires = meta.get_all("Requires-Dist")
    ray = [r for r in requires if r.startswith("ray")]
    assert ray and all("extra == " in r for r in ray), ray  # an extra, with token auth's 2.52
    assert all(">=2.52" in r for r in ray), ray
    assert [r for r in requires if r.startswith("tomli")] == ["tomli>=2.0"]  # listed once


def test_the_sdist_carries_what_a_build_needs(clone, tmp_path):
    out = tmp_path / "sdist"
    code = "import sys; from setuptools import build_meta as b; print(b.build_sdist(sys.argv[1]))"
    env = {**os.environ, "NERFLAB_BUILD_KERNELS": "0"}
    done = subprocess.run(
        [sys.executable, "-c", code, str(out)],
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    name = done.stdout.strip().splitlines()[-1]
    with tarfile.open(out / name) as tar:
        members = {m.split("/", 1)[1] for m in tar.getnames() if "/" in m}
    assert {*DATA, BASELINES, "setup.py", "pyproject.toml", "constraints.txt"} <= members


def test_the_constraints_pin_every_direct_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [*project["dependencies"], *sum(project["optional-dependencies"].values(), [])]
    names = {_name(r) for r in wanted} - {"nerflab"}
    pins = {
        _name(ln): ln
        for ln in (ROOT / "constraints.txt").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    }
    assert names - set(pins) == set()
    assert all("==" in pin for pin in pins.values())


def _name(requirement: str) -> str:
    """``Mitsuba>=3.5,<4 ; marker`` -> ``mitsuba`` (PEP 503 normalised, extras dropped)."""
    for stop in "<>=!~;[ ":
        requirement = requirement.split(stop, 1)[0]
    return requirement.strip().lower().replace("_", "-")


PROBE = """
import json, torch
from nerf.components.encodings import hash_encode_reference
from nerf.kernels import extensions as k
k.prepare(torch.device("cpu"))
g = torch.Generator().manual_seed(0)
x, table = torch.rand(257, 3, generator=g) * 2 - 1, torch.randn(4, 2**10, 2, generator=g)
fused = k.hash_encode(x, table, [16, 32, 64, 128])
close = torch.allclose(fused, hash_encode_reference(x, table, [16, 32, 64, 128]), atol=1e-5)
print(json.dumps({"file": k.__file__, "origins": [e.origin for e in k.EXTENSIONS], "close": close}))
"""


@pytest.mark.slow
def test_kernels_built_into_the_wheel_load_without_a_first_use_build(clone, tmp_path):
    """A wheel built where torch imports carries both modules and loads them (no cache written)."""
    wheel = _wheel(clone, tmp_path / "dist", build_kernels=True)
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    recorded = json.loads((site / "nerf/kernels/prebuilt.json").read_text())
    assert sorted(recorded) == ["nerflab_hashgrid", "nerflab_march"]
    cache = tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": str(site), "XDG_CACHE_HOME": str(cache)}
    env.pop("NERFLAB_NO_KERNELS", None)
    done = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    probe = json.loads(done.stdout.splitlines()[-1])
    assert probe["file"].startswith(str(site))  # the wheel's package, not the checkout's
    assert probe["origins"] == ["built at install time"] * 2, done.stderr
    assert probe["close"]
    assert not (cache / "nerflab").exists()  # no first-use build


def test_without_ray_a_batch_runs_here_and_a_cluster_is_refused(monkeypatch, tmp_path, caplog):
    real = jobs.importlib.util.find_spec
    monkeypatch.setattr(
        jobs.importlib.util, "find_spec", lambda n, *a: None if n == "ray" else real(n, *a)
    )
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert jobs.ray_installed(jobs.BatchConfig(log_dir=tmp_path)) is False
    assert "pip install 'nerflab[ray]'" in caplog.text
    with pytest.raises(jobs.BatchError, match=r"HEAD:6379: Ray is not installed.*nerflab\[ray\]"):
        jobs.ray_installed(jobs.BatchConfig(log_dir=tmp_path, address="HEAD:6379"))
