"""Helpers shared by the tests (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.core.conventions import Pinhole
from synth.layouts import write_blender_layout


def load_transforms(ds: Path) -> dict:
    return json.loads((ds / "transforms.json").read_text())


def pose_and_cam(ds: Path, frame: int):
    t = load_transforms(ds)
    f = t["frames"][frame]
    cam = Pinhole(t["fl_x"], t["fl_y"], t["cx"], t["cy"], t["w"], t["h"])
    return np.array(f["transform_matrix"]), cam, f


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def to_blender_layout(src: Path, dst: Path) -> Path:
    """The NeRF-synthetic layout of the nerflab dataset ``src`` (no aabb, no meta.json), in ``dst``."""
    write_blender_layout(Path(src), Path(dst))
    return Path(dst)
