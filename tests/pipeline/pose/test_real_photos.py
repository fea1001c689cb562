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
from pipeline.pose.truth import score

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


def _strecha_camera(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """``K`` ``[3, 3]``, world_from_cam ``[4, 4]`` (OpenCV axes) and the image size of a camera in
    Strecha's format: K (3 rows), distortion, R (3 rows, world from camera), centre, size."""
    rows = [
        list(map(float, line.split())) for line in path.read_text().splitlines() if line.strip()
    ]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = np.array(rows[4:7]), np.array(rows[7])
    return np.array(rows[:3]), m, (int(rows[8][0]), int(rows[8][1]))


@pytest.mark.slow
def test_calibrated_photos_give_the_calibrated_focal_length(tmp_path):
    """openMVG/SfM_quality_evaluation's fountain-P11 (Strecha et al. 2008): 11 photos of a facade,
    calibrated cameras, undistorted; no EXIF, so the focal length is the pose stage's own."""
    photos = _photo_set("fountain/images")
    cameras = {
        p.name.removesuffix(".camera"): _strecha_camera(p)
        for p in (ROOT / "fountain" / "cameras").glob("*.camera")
    }
    report = run_pose(photos, tmp_path / "out", PoseConfig(intrinsics="estimate"))
    assert report["n_delivered"] == len(cameras)
    k, _, (w_full, _) = next(iter(cameras.values()))
    for f, w, _ in _frame_focals(tmp_path / "out").values():
        assert abs(f * w_full / w / ((k[0, 0] + k[1, 1]) / 2) - 1) < 0.01  # within 1 %
    t = json.loads((tmp_path / "out" / "transforms.json").read_text())
    est = {
        Path(f["file_path"]).stem + ".jpg": np.array(f["transform_matrix"])
        @ np.diag([1, -1, -1, 1])
        for f in t["frames"]
    }
    truth = {n: c[1] for n, c in cameras.items()}
    c = np.stack([m[:3, 3] for m in truth.values()])
    radius = float(np.median(np.linalg.norm(c - c.mean(0), axis=1)))
    s = score(est, truth, sorted(truth), radius, PoseConfig())["summary"]
    assert s["n_correct"] == len(truth) and s["rotation_error_deg"]["mean"] < 0.5


@pytest.mark.slow
def test_phone_photos_agree_with_colmap_run_directly(tmp_path):
    """NVlabs/instant-ngp's ``data/nerf/fox/images``: 50 phone photos, 1080 x 1920, no EXIF. The
    reference is COLMAP's own pipeline with an OPENCV camera at full size (tests.colmap_reference);
    the pose stage's cameras must agree with it: rotations within 0.3 deg, focal within 0.5 %."""
    from tests.colmap_reference import calibrate, transforms_of

    photos = _photo_set("fox")
    ref = tmp_path / "reference"
    (ref / "work").mkdir(parents=True)
    rec, _ = calibrate(photos, ref / "work")
    reference = transforms_of(rec)
    (ref / "transforms.json").write_text(json.dumps(reference))
    report = run_pose(photos, tmp_path / "out", PoseConfig(intrinsics="estimate"), truth_dir=ref)
    n = len(list(photos.iterdir()))
    assert report["n_delivered"] >= n - 1
    assert report["camera_model"]["model"] != "PINHOLE"  # the phone's lens is kept
    s = report["truth"]["summary"]
    assert s["rotation_error_deg"]["mean"] < 0.3
    assert abs(report["truth"]["intrinsics"]["focal_error_pct"]) < 0.5
