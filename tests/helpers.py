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
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def to_blender_layout(src: Path, dst: Path) -> Path:
    """The NeRF-synthetic layout of the nerflab dataset ``src`` (no aabb, no meta.json), in ``dst``."""
    write_blender_layout(Path(src), Path(dst))
    return Path(dst)


# The flat ``field`` tables that config.json held before the field config was split by kind.
LEGACY_FAST_FIELD = {
    "kind": "hashgrid",
    "depth": 8,
    "width": 256,
    "skips": [4],
    "pos_freqs": 10,
    "dir_freqs": 4,
    "positional_encoding": True,
    "include_input": True,
    "view_dependence": True,
    "color_width": 128,
    "density_activation": "softplus",
    "levels": 12,
    "features_per_level": 2,
    "log2_table_size": 17,
    "base_resolution": 16,
    "finest_resolution": 512,
    "hidden_width": 32,
    "sh_degree": 3,
}
LEGACY_PAPER_SMALL_FIELD = {
    "kind": "mlp",
    "depth": 4,
    "width": 128,
    "skips": [2],
    "pos_freqs": 10,
    "dir_freqs": 4,
    "positional_encoding": True,
    "include_input": True,
    "view_dependence": True,
    "color_width": 64,
    "density_activation": "softplus",
    "levels": 16,
    "features_per_level": 2,
    "log2_table_size": 19,
    "base_resolution": 16,
    "finest_resolution": 1024,
    "hidden_width": 64,
    "sh_degree": 4,
}
