"""A reference calibration of real photos by COLMAP run directly, to score the pose stage against.

    python -m tests.colmap_reference PHOTOS OUT [--max-side 4096]

COLMAP's own pipeline with none of the pose stage's choices: SIFT on every photo at up to
``--max-side`` pixels a side (default: the full size), one OPENCV camera for all of them (fx, fy,
cx, cy, k1, k2, p1, p2; the principal point held at the centre as COLMAP's mapper does by
default), exhaustive matching and the incremental mapper, single-threaded with seed 0. ``OUT``
gets ``transforms.json`` in the truth layout the pose stage's ``--truth`` reads (OpenGL
world-from-camera per file stem, the largest model's camera with its distortion) and
``reference.json`` (how it was made: COLMAP's version, the timings, registered views, reprojection
error). ``nerflab pose PHOTOS --out P --truth OUT`` then reports the rotations, centres and focal
length against it. Photos are read as stored: the sets it is meant for are upright already.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.core.conventions import opengl_from_opencv, world_from_cam_opencv
from tests.real_photos import source_out_max_side

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
USAGE = "usage: python -m tests.colmap_reference PHOTOS OUT [--max-side N]"


def calibrate(photos: Path, work: Path, max_side: int = 4096) -> tuple[object, dict]:
    """The largest incremental model of ``photos`` (a ``pycolmap.Reconstruction``) and timings."""
    import pycolmap

    names = sorted(p.name for p in photos.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    db = work / "database.db"
    pycolmap.set_random_seed(0)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_side
    extraction.num_threads = 1
    timings = {}
    t0 = time.perf_counter()
    pycolmap.extract_features(
        db,
        photos,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    timings["extract_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    timings["match_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    options.num_threads = 1
    (work / "sparse").mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(db, photos, work / "sparse", options=options)
    timings["map_s"] = time.perf_counter() - t0
    if not recs:
        raise RuntimeError(f"{photos}: COLMAP registered no model")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    return rec, timings


def transforms_of(rec) -> dict:
    """``rec`` (one camera) as the truth layout's transforms.json: OpenGL world-from-camera."""
    cam = next(iter(rec.cameras.values()))
    fx, fy, cx, cy, k1, k2, p1, p2 = (float(v) for v in cam.params)
    frames = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        img = rec.image(image_id)
        c2w = opengl_from_opencv(
            world_from_cam_opencv(np.asarray(img.cam_from_world().matrix(), np.float64))
        )
        frames.append({"file_path": f"images/{img.name}", "transform_matrix": c2w.tolist()})
    return {
        "camera_model": "OPENCV",
        "w": int(cam.width),
        "h": int(cam.height),
        "fl_x": fx,
        "fl_y": fy,
        "cx": cx,
        "cy": cy,
        "k1": k1,
        "k2": k2,
        "p1": p1,
        "p2": p2,
        "frames": frames,
    }


def main(argv: list[str] | None = None) -> int:
    import pycolmap

    parsed = source_out_max_side(argv, 4096, USAGE)
    if parsed is None:
        return 2
    photos, out, max_side = Path(parsed[0]), parsed[1], parsed[2]
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as work:
        rec, timings = calibrate(photos, Path(work), max_side)
        (out / "transforms.json").write_text(json.dumps(transforms_of(rec), indent=1))
    n_photos = sum(p.suffix.lower() in PHOTO_SUFFIXES for p in photos.iterdir())
    record = {
        "photos": str(photos),
        "pycolmap": pycolmap.__version__,
        "camera_model": "OPENCV",
        "max_side": max_side,
        "registered": f"{rec.num_reg_images()} of {n_photos}",
        "points": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "timings": timings,
    }
    (out / "reference.json").write_text(json.dumps(record, indent=1))
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
