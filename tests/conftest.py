"""Shared fixtures: tiny datasets rendered by code in the test session (never downloaded)."""

from __future__ import annotations

from pathlib import Path

import pytest

from synth.dataset import RenderConfig, synthesize


@pytest.fixture(scope="session")
def tiny_sphere(tmp_path_factory) -> Path:
    """8 views at 32x32 of the unit sphere scene (llvm or whatever variant the machine picks)."""
    out = tmp_path_factory.mktemp("ds") / "sphere"
    synthesize("sphere", out, RenderConfig(res=32, views=8, spp=16, seed=0))
    return out


@pytest.fixture(scope="session")
def tiny_multi(tmp_path_factory) -> Path:
    """8 views at 48x48 of the occluding multi-object scene."""
    out = tmp_path_factory.mktemp("ds") / "multi"
    synthesize("multi", out, RenderConfig(res=48, views=8, spp=16, seed=1))
    return out


@pytest.fixture(scope="session")
def sfm_default(tmp_path_factory) -> Path:
    """32 views at 256x256 of the textured default scene: enough for SfM to register every view

    (at 24 views and 16 spp one view came out 44 degrees off with the global mapper)."""
    out = tmp_path_factory.mktemp("ds") / "sfm_default"
    synthesize("default", out, RenderConfig(res=256, views=32, spp=16, seed=0))
    return out
