"""Real photographs through the pose stage (slow; skipped unless ``$NERFLAB_REAL_PHOTOS`` holds
the sets that ``python -m tests.real_photos`` prepares from public repositories)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.pose.config import PoseConfig
from pipeline.pose.stage import run_pose

ROOT = Path(os.environ.get("NERFLAB_REAL_PHOTOS", "/nonexistent"))


def _photo_set(name: str) -> Path:
    d = ROOT / name
    if not d.is_dir() or not any(d.iterdir()):
        pytest.skip(f"{d}: no real photos (prepare them with python -m tests.real_photos)")
    return d


def _frame_focals(out: Path) -> dict[str, tuple[float, int, int]]:
    t = json.loads((out / "transforms.json").read_text())
    return {
        f["file_path"]: (f.get("fl_x", t["fl_x"]), f.get("w", t["w"]), f.get("h", t["h"]))
        for f in t["frames"]
    }


@pytest.mark.slow
def test_a_phone_held_both_ways_is_posed_upright_with_two_cameras(tmp_path):
    """alicevision/dataset_monstree: iPhone 7 photos, most tagged portrait (EXIF orientation 6)."""
    photos = _photo_set("monstree")
    report = run_pose(photos, tmp_path / "out", PoseConfig(intrinsics="estimate"))
    n = len(list(photos.iterdir()))
    assert report["n_delivered"] >= n - 2
    cams = _frame_focals(tmp_path / "out")
    sizes = {(w, h) for _, w, h in cams.values()}
    assert len(sizes) == 2 and len({tuple(sorted(s)) for s in sizes}) == 1  # portrait, landscape
    # one lens held two ways: the two cameras' focal lengths (same pixels) agree within 2 %
    by_size = {}
    for f, w, h in cams.values():
        by_size.setdefault((w, h), f)
    f1, f2 = by_size.values()
    assert abs(f1 / f2 - 1) < 0.02
    # EXIF 28 mm equivalent on the image diagonal; COLMAP's refinement stays within 10 % of it
    w, h = next(iter(sizes))
    assert abs(f1 / (28 / 43.2666 * np.hypot(w, h)) - 1) < 0.1


@pytest.mark.slow
def test_internet_photos_of_several_cameras_each_get_their_own(tmp_path):
    """cvg/Hierarchical-Localization's sacre_coeur: 10 photos, 10 sizes, no EXIF."""
    photos = _photo_set("sacre_coeur")
    report = run_pose(photos, tmp_path / "out", PoseConfig(intrinsics="estimate"))
    assert report["n_delivered"] >= 8
    cams = _frame_focals(tmp_path / "out")
    assert len({(w, h) for _, w, h in cams.values()}) == len(cams)  # every size its own camera
