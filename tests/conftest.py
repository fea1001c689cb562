"""Shared fixtures: tiny datasets rendered by code in the test session (never downloaded)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


def load_transforms(ds: Path) -> dict:
    return json.loads((ds / "transforms.json").read_text())


@pytest.fixture(scope="session")
def tiny_sphere(tmp_path_factory) -> Path:
    """8 views at 32x32 of the unit sphere scene (llvm or whatever variant the machine picks)."""
    from synth.dataset import RenderConfig, synthesize

    out = tmp_path_factory.mktemp("ds") / "sphere"
    synthesize("sphere", out, RenderConfig(res=32, views=8, spp=16, seed=0))
    return out


@pytest.fixture(scope="session")
def tiny_multi(tmp_path_factory) -> Path:
    """8 views at 48x48 of the occluding multi-object scene."""
    from synth.dataset import RenderConfig, synthesize

    out = tmp_path_factory.mktemp("ds") / "multi"
    synthesize("multi", out, RenderConfig(res=48, views=8, spp=16, seed=1))
    return out


def pose_and_cam(ds: Path, frame: int):
    from pipeline.conventions import Pinhole

    t = load_transforms(ds)
    f = t["frames"][frame]
    cam = Pinhole(t["fl_x"], t["fl_y"], t["cx"], t["cy"], t["w"], t["h"])
    return np.array(f["transform_matrix"]), cam, f


@pytest.fixture(scope="session")
def sfm_default(tmp_path_factory) -> Path:
    """32 views at 256x256 of the textured default scene: enough for SfM to register every view

    (at 24 views and 16 spp one view came out 44 degrees off with the global mapper)."""
    from synth.dataset import RenderConfig, synthesize

    out = tmp_path_factory.mktemp("ds") / "sfm_default"
    synthesize("default", out, RenderConfig(res=256, views=32, spp=16, seed=0))
    return out
