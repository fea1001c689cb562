"""Fixtures of the nerf tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from synth.dataset import RenderConfig, synthesize


@pytest.fixture(scope="module")
def default_tiny(tmp_path_factory) -> Path:
    """16 views at 32x32 of the textured default scene (rendered again for each module that uses
    it)."""
    out = tmp_path_factory.mktemp("ds") / "default"
    synthesize("default", out, RenderConfig(res=32, views=16, spp=16, seed=2))
    return out
