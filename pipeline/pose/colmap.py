"""COLMAP structure-from-motion through pycolmap: the only module that imports pycolmap.

Everything leaves this module as numpy: camera poses as ``world_from_cam`` matrices in the
OpenCV/COLMAP camera convention (+X right, +Y down, +Z forward; COLMAP itself stores the inverse,
``cam_from_world``, as a scalar-first quaternion and a translation), points as ``[n, 3]`` arrays.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.core.conventions import Pinhole, world_from_cam_opencv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SfmOptions:
    mapper: Literal["global", "incremental"] = "global"
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    intrinsics: Pinhole | None = None  # known PINHOLE intrinsics (fixed), or None to estimate
    seed: int = 0
    max_image_size: int = 3200
    num_threads: int = 1  # 1: deterministic (COLMAP with several threads varies run to run)
    sequential_overlap: int = 10  # sequential matcher: neighbours matched per image


@dataclass
class Component:
    """One connected reconstruction."""

    poses: dict[str, np.ndarray]  # image name -> [4, 4] world_from_cam (OpenCV axes)
    points: np.ndarray  # [n, 3] sparse points
    point_errors: np.ndarray  # [n] reprojection error in pixels
    track_lengths: np.ndarray  # [n] images observing each point
    mean_reprojection_error: float
    camera: dict  # model name and params of the (first) camera


@dataclass
class SfmResult:
    components: list[Component]  # largest first
    timings: dict = field(default_factory=dict)  # seconds per step
    n_keypoints: dict = field(default_factory=dict)  # image name -> keypoints
    n_verified_pairs: int = 0  # pairs with >= 15 inlier matches
    has_cuda: bool = False


@contextlib.contextmanager
def _quiet():
    import pycolmap

    logging_mod = getattr(pycolmap, "logging", None)
    old = getattr(logging_mod, "minloglevel", None) if logging_mod else None
    if logging_mod is not None:
        with contextlib.suppress(Exception):
            logging_mod.minloglevel = 2
    try:
        yield
    finally:
        if logging_mod is not None and old is not None:
            with contextlib.suppress(Exception):
                logging_mod.minloglevel = old


def run_sfm(image_dir: Path, image_names: list[str], work_dir: Path, opts: SfmOptions) -> SfmResult:
    """Extract SIFT, match, map. Writes ``database.db`` and the models under ``work_dir``."""
    import pycolmap

    work_dir.mkdir(parents=True, exist_ok=True)
    db_path = work_dir / "database.db"
    if db_path.exists():
        db_path.unlink()
    pycolmap.set_random_seed(opts.seed)
    device = pycolmap.Device.cuda if pycolmap.has_cuda else pycolmap.Device.cpu
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"  # known intrinsics start from (and keep) their values; else estimated
    if opts.intrinsics is not None:
        k = opts.intrinsics
        reader.camera_params = f"{k.fl_x},{k.fl_y},{k.cx},{k.cy}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.num_threads = opts.num_threads
    timings = {}
    with _quiet():
        t0 = time.perf_counter()
        pycolmap.extract_features(db_path, image_dir, image_names=image_names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction, device=device)
        timings["extract_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = opts.num_threads
        if opts.matcher == "exhaustive":
            pycolmap.match_exhaustive(db_path, matching_options=matching, device=device)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = opts.sequential_overlap
            pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing, device=device)
        timings["match_s"] = time.perf_counter() - t0
        n_kp, n_pairs = _database_stats(db_path)
        out_dir = work_dir / "mapper"
        out_dir.mkdir(exist_ok=True)
        t0 = time.perf_counter()
        recs = _map(db_path, image_dir, out_dir, opts)
        timings["map_s"] = time.perf_counter() - t0
    comps = sorted((_component(r) for r in recs.values()), key=lambda c: -len(c.poses))
    ordered = sorted(recs.values(), key=lambda r: -r.num_reg_images())
    for i, rec in enumerate(ordered):
        _write_model(rec, work_dir / "sparse" / str(i))
    return SfmResult(comps, timings, n_kp, n_pairs, bool(pycolmap.has_cuda))


def _map(db_path: Path, image_dir: Path, out_dir: Path, opts: SfmOptions) -> dict:
    import pycolmap

    fixed = opts.intrinsics is not None
    if opts.mapper == "incremental":
        o = pycolmap.IncrementalPipelineOptions()
        o.random_seed = opts.seed
        o.num_threads = opts.num_threads
        o.ba_refine_focal_length = not fixed
        o.ba_refine_principal_point = False
        o.ba_refine_extra_params = not fixed
        return pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=o)
    o = pycolmap.GlobalPipelineOptions()
    o.random_seed = opts.seed
    o.num_threads = opts.num_threads
    ba = o.mapper.bundle_adjustment
    ba.refine_focal_length = not fixed
    ba.refine_principal_point = False
    ba.refine_extra_params = not fixed
    return pycolmap.global_mapping(db_path, image_dir, out_dir, options=o)


def _database_stats(db_path: Path) -> tuple[dict, int]:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        n_kp = {img.name: db.num_keypoints_for_image(img.image_id) for img in db.read_all_images()}
        pairs = 0
        geoms = db.read_two_view_geometries()
        for item in (geoms[1] if isinstance(geoms, tuple) else geoms):
            inl = getattr(item, "inlier_matches", None)
            if inl is not None and len(inl) >= 15:
                pairs += 1
    except Exception as e:  # statistics only; never fail the run for them
        log.debug("database statistics unavailable: %s", e)
        n_kp, pairs = {}, 0
    finally:
        db.close()
    return n_kp, pairs


def _component(rec) -> Component:
    poses = {}
    for image_id in rec.reg_image_ids():
        img = rec.image(image_id)
        if not img.has_pose:
            continue
        poses[img.name] = world_from_cam_opencv(np.asarray(img.cam_from_world().matrix(), np.float64))
    pts = [(p.xyz, p.error, p.track.length()) for p in rec.points3D.values()]
    xyz = np.array([p[0] for p in pts], np.float64).reshape(-1, 3)
    err = np.array([p[1] for p in pts], np.float64)
    tl = np.array([p[2] for p in pts], np.int64)
    cam = next(iter(rec.cameras.values()))
    return Component(poses, xyz, err, tl, float(rec.compute_mean_reprojection_error()),
                     {"model": str(cam.model.name) if hasattr(cam.model, "name") else str(cam.model),
                      "params": [float(x) for x in cam.params], "width": int(cam.width), "height": int(cam.height)})


def _write_model(rec, out: Path) -> None:
    """COLMAP model as binary and text, and the sparse points as PLY."""
    out.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out))
    text = out / "text"
    text.mkdir(exist_ok=True)
    rec.write_text(str(text))
    rec.export_PLY(str(out / "points3D.ply"))


def pycolmap_version() -> str:
    import pycolmap

    return getattr(pycolmap, "__version__", "?")


