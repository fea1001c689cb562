"""COLMAP structure-from-motion through pycolmap: the only module that imports pycolmap.

Everything leaves this module as numpy: camera poses as ``world_from_cam`` matrices in the
OpenCV/COLMAP camera convention (+X right, +Y down, +Z forward; COLMAP itself stores the inverse,
``cam_from_world``, as a scalar-first quaternion and a translation), points as ``[n, 3]`` arrays.

One database, several maps: :func:`run_sfm` extracts SIFT features, matches them and maps once;
:func:`remap` maps the same database again with another mapper or another camera model (the
shared camera's model is rewritten in the database first), so that reconstructions can be compared
on identical matches. The verified matches of the database leave as :class:`PairMatches` on each
component's normalised image plane (the component's own camera model, distortion included,
undoes the lens), for truth-free checks of the poses (:mod:`pipeline.pose.confidence`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from pipeline.core.conventions import Pinhole, world_from_cam_opencv
from pipeline.pose.colmap_db import renumber_images
from pipeline.pose.working import CameraGroup

log = logging.getLogger(__name__)

CameraModel = Literal["PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]
MIN_PAIR_INLIERS = (
    15  # a verified pair counts (and is checked) with at least this many inlier matches
)


@dataclass(frozen=True)
class CameraSpec:
    """The one camera all images share (COLMAP ``CameraMode.SINGLE``)."""

    model: CameraModel = "PINHOLE"
    params: tuple[float, ...] | None = (
        None  # start values in COLMAP's order for the model; None: COLMAP guesses
    )
    refine_focal: bool = True  # bundle adjustment refines the focal length(s)
    refine_extra: bool = True  # bundle adjustment refines the distortion coefficients

    @property
    def label(self) -> str:
        return self.model.lower()


def camera_spec_from_pinhole(
    cam: Pinhole, model: CameraModel | None = None, refine_extra: bool = False
) -> CameraSpec:
    """Known intrinsics as a fixed camera: PINHOLE (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k1),
    RADIAL (f, cx, cy, k1, k2) or OPENCV (fx, fy, cx, cy, k1, k2, p1, p2).

    Raises:
        ValueError: a distortion with k3 or k4 (COLMAP's OPENCV model has k1, k2, p1, p2 only), or
            one that SIMPLE_RADIAL (k1 alone, one focal length) or RADIAL (k1, k2) cannot hold.
    """
    d = cam.distortion
    model = model or ("PINHOLE" if d.is_identity else "OPENCV")
    if d.k3 or d.k4:
        raise ValueError(f"k3 = {d.k3}, k4 = {d.k4}: COLMAP's OPENCV model has k1, k2, p1, p2 only")
    if model == "PINHOLE":
        if not d.is_identity:
            raise ValueError(f"a PINHOLE camera cannot keep the known distortion {d.as_json()}")
        params = (cam.fl_x, cam.fl_y, cam.cx, cam.cy)
    elif model == "SIMPLE_RADIAL":
        if d.k2 or d.p1 or d.p2 or cam.fl_x != cam.fl_y:
            raise ValueError(
                f"SIMPLE_RADIAL (one focal length, k1 only) cannot hold fl_x = {cam.fl_x}, "
                f"fl_y = {cam.fl_y} and {d.as_json()}"
            )
        params = (cam.fl_x, cam.cx, cam.cy, d.k1)
    elif model == "RADIAL":
        if d.p1 or d.p2 or cam.fl_x != cam.fl_y:
            raise ValueError(
                f"RADIAL (one focal length, k1 and k2) cannot hold fl_x = {cam.fl_x}, "
                f"fl_y = {cam.fl_y} and {d.as_json()}"
            )
        params = (cam.fl_x, cam.cx, cam.cy, d.k1, d.k2)
    else:
        params = (cam.fl_x, cam.fl_y, cam.cx, cam.cy, d.k1, d.k2, d.p1, d.p2)
    return CameraSpec(
        model, tuple(float(p) for p in params), refine_focal=False, refine_extra=refine_extra
    )


@dataclass(frozen=True)
class SfmOptions:
    mapper: Literal["global", "incremental"] = "global"
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    intrinsics: Pinhole | None = (
        None  # known PINHOLE intrinsics (fixed), or None to estimate (used when camera is None)
    )
    seed: int = 0
    max_image_size: int = 3200
    num_threads: int = 1  # 1: deterministic (COLMAP with several threads varies run to run)
    # threads of SIFT extraction, whose features are the same on any number of them (the image
    # ids are put back into the names' order); 0: every core this process may use
    extraction_threads: int = 0
    sequential_overlap: int = 10  # sequential matcher: neighbours matched per image
    camera: CameraSpec | None = (
        None  # the shared camera; None: PINHOLE, fixed to ``intrinsics`` when given
    )
    # views that share a camera (pipeline.pose.working.camera_groups); empty: all share one
    groups: tuple[CameraGroup, ...] = ()

    @property
    def camera_spec(self) -> CameraSpec:
        if self.camera is not None:
            return self.camera
        if self.intrinsics is not None:
            return camera_spec_from_pinhole(self.intrinsics.undistorted)
        return CameraSpec()


class ViewStats(NamedTuple):
    """What a reconstruction says about one of its registered views."""

    n_points3D: int  # observations of the view that have a triangulated point
    mean_track_length: float  # mean number of views observing those points
    mean_reprojection_error_px: (
        float  # mean of those points' reprojection errors (COLMAP's per-point mean)
    )


class PairMatches(NamedTuple):
    """The inlier matches of one verified image pair, on a camera's normalised image plane."""

    name1: str
    name2: str
    xy1: (
        np.ndarray
    )  # [n, 2] normalised (x/z, y/z, OpenCV axes) points in view 1, lens distortion undone
    xy2: np.ndarray  # [n, 2] the matching points in view 2


@dataclass
class Component:
    """One connected reconstruction."""

    poses: dict[str, np.ndarray]  # image name -> [4, 4] world_from_cam (OpenCV axes)
    points: np.ndarray  # [n, 3] sparse points
    point_errors: np.ndarray  # [n] reprojection error in pixels
    track_lengths: np.ndarray  # [n] images observing each point
    mean_reprojection_error: float
    camera: dict  # model name, params and size of the camera most registered views share
    views: dict[str, ViewStats] = field(default_factory=dict)  # image name -> per-view statistics
    pairs: list[PairMatches] = field(
        default_factory=list
    )  # verified pairs of registered views, normalised
    mapper: str = ""  # the mapper that built it
    rec: object = field(
        default=None, repr=False, compare=False
    )  # the pycolmap.Reconstruction (to write it)
    cameras: dict[str, dict] = field(default_factory=dict)  # image name -> its camera (as camera)

    def views_per_camera(self) -> list[int]:
        """How many registered views each distinct camera of :attr:`cameras` has."""
        return list(Counter(json.dumps(c, sort_keys=True) for c in self.cameras.values()).values())

    @property
    def mean_focal_px(self) -> float:
        """Mean focal length in pixels (to express normalised-plane distances in pixels)."""
        p, model = self.camera["params"], self.camera["model"]
        return (
            float(p[0])
            if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
            else float(p[0] + p[1]) / 2
        )


@dataclass
class SfmResult:
    components: list[Component]  # largest first
    timings: dict = field(default_factory=dict)  # seconds per step
    n_keypoints: dict = field(default_factory=dict)  # image name -> keypoints
    n_verified_pairs: int = 0  # pairs with >= 15 inlier matches
    has_cuda: bool = False
    db_path: Path | None = None  # the database (features and matches) the maps were built from
    image_dir: Path | None = None  # the folder COLMAP read the images from
    work_dir: Path | None = None  # where the database and the mapper outputs lie
    options: SfmOptions | None = None  # the options of the first map


def _extraction_groups(
    image_names: list[str], groups: tuple[CameraGroup, ...], spec: CameraSpec
) -> list[tuple[tuple[str, ...], tuple[float, ...] | None]]:
    """``(names, start params)`` per camera: the given groups (their EXIF focal length as the start
    value of an estimated camera), or all names with ``spec``'s values."""
    wanted = set(image_names)
    if spec.params is not None or not groups:
        return [(tuple(image_names), spec.params)]
    out = []
    for g in groups:
        names = tuple(n for n in g.names if n in wanted)
        if names:
            out.append((names, _start_params(g, spec.model)))
    return out


def _start_params(g: CameraGroup, model: CameraModel) -> tuple[float, ...] | None:
    """COLMAP start values of a group's camera from its EXIF focal length (None: COLMAP's)."""
    if g.focal_px is None:
        return None
    f, cx, cy = g.focal_px, g.width / 2, g.height / 2
    return {
        "SIMPLE_PINHOLE": (f, cx, cy),
        "SIMPLE_RADIAL": (f, cx, cy, 0.0),
        "RADIAL": (f, cx, cy, 0.0, 0.0),
        "PINHOLE": (f, f, cx, cy),
        "OPENCV": (f, f, cx, cy, 0.0, 0.0, 0.0, 0.0),
    }[model]


def extraction_threads(opts: SfmOptions) -> int:
    """Threads of SIFT extraction
    (:attr:`SfmOptions.extraction_threads`; 0: the cores this process may use, at most
    ``OMP_NUM_THREADS`` where the environment sets it, as a batch job's reservation does)."""
    if opts.extraction_threads > 0:
        return opts.extraction_threads
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity call on this platform
        cores = os.cpu_count() or 1
    omp = os.environ.get("OMP_NUM_THREADS", "")
    return max(1, min(cores, int(omp)) if omp.isdigit() and int(omp) > 0 else cores)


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


def features_and_matches(
    db_path: Path, image_dir: Path, image_names: list[str], opts: SfmOptions
) -> dict[str, float]:
    """SIFT features of ``image_names`` and their verified matches into a new database at
    ``db_path``; returns the seconds of each (``extract_s``, ``match_s``).

    The same database on any number of threads: extraction runs on :func:`extraction_threads`, and
    the image ids are then put into the names' order
    (:func:`pipeline.pose.colmap_db.renumber_images`); matching and its geometric verification,
    whose RANSAC draws depend on the thread that runs a pair, run on ``opts.num_threads``."""
    import pycolmap

    device = pycolmap.Device.cuda if pycolmap.has_cuda else pycolmap.Device.cpu
    spec = opts.camera_spec
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    threads = extraction_threads(opts)
    extraction.num_threads = threads
    log.info(
        "pose: SIFT features of %d images (at most %d px a side)",
        len(image_names),
        opts.max_image_size,
    )
    t0 = time.perf_counter()
    groups = _extraction_groups(image_names, opts.groups, spec)
    for names, params in groups:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = spec.model  # known intrinsics start from (and keep) their values
        if params is not None:
            reader.camera_params = ",".join(repr(float(p)) for p in params)
        pycolmap.extract_features(  # one call, one camera (CameraMode.SINGLE)
            db_path,
            image_dir,
            image_names=list(names),
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=device,
        )
    renumber_images(db_path, [n for names, _ in groups for n in names])
    timings = {"extract_s": time.perf_counter() - t0}
    n = len(image_names)
    log.info(
        "pose: features in %.0f s; %s matching (%s)",
        timings["extract_s"],
        opts.matcher,
        f"{n * (n - 1) // 2} pairs" if opts.matcher == "exhaustive" else "neighbours in order",
    )
    t0 = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    # one thread: COLMAP's matcher and verifier still run side by side (on the fox's 50 photos
    # 110-124 s, against 144 s for matching on two threads and verifying apart on one)
    matching.num_threads = opts.num_threads
    if opts.matcher == "exhaustive":
        pycolmap.match_exhaustive(db_path, matching_options=matching, device=device)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.sequential_overlap
        pycolmap.match_sequential(
            db_path, matching_options=matching, pairing_options=pairing, device=device
        )
    timings["match_s"] = time.perf_counter() - t0
    return timings


def run_sfm(image_dir: Path, image_names: list[str], work_dir: Path, opts: SfmOptions) -> SfmResult:
    """Extract SIFT, match, map. Writes ``database.db`` and the models under ``work_dir``."""
    import pycolmap

    work_dir.mkdir(parents=True, exist_ok=True)
    db_path = work_dir / "database.db"
    if db_path.exists():
        db_path.unlink()
    pycolmap.set_random_seed(opts.seed)
    spec = opts.camera_spec
    with _quiet():
        timings = features_and_matches(db_path, image_dir, image_names, opts)
        n_kp, n_pairs = _database_stats(db_path)
        log.info(
            "pose: %d verified pairs in %.0f s; %s mapping",
            n_pairs,
            timings["match_s"],
            opts.mapper,
        )
        out_dir = work_dir / "mapper"
        out_dir.mkdir(exist_ok=True)
        t0 = time.perf_counter()
        recs = _map(db_path, image_dir, out_dir, opts.mapper, spec, opts)
        timings["map_s"] = time.perf_counter() - t0
    matches = _verified_matches(db_path)
    comps = _components(recs, matches, opts.mapper)
    write_models(comps, work_dir / "sparse")
    return SfmResult(
        comps, timings, n_kp, n_pairs, bool(pycolmap.has_cuda), db_path, image_dir, work_dir, opts
    )


def remap(
    result: SfmResult,
    mapper: Literal["global", "incremental"],
    camera: CameraSpec,
    cameras_from=None,
) -> tuple[list[Component], float]:
    """Map ``result``'s database again with ``mapper`` and the shared ``camera`` (its model and
    start values are written into the database first; with ``cameras_from``, a reconstruction of
    several cameras, each camera's own values). Returns the components, largest first, and the
    seconds the mapping took. Nothing is written under ``sparse/`` (see :func:`write_models`)."""
    import pycolmap

    opts = result.options or SfmOptions()
    if cameras_from is not None:
        _database_cameras_from(result.db_path, cameras_from)
    else:
        _set_database_camera(result.db_path, camera)
    out_dir = result.work_dir / "mapper" / f"{mapper}-{camera.label}"
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    pycolmap.set_random_seed(opts.seed)
    with _quiet():
        t0 = time.perf_counter()
        recs = _map(result.db_path, result.image_dir, out_dir, mapper, camera, opts)
        seconds = time.perf_counter() - t0
    return _components(recs, _verified_matches(result.db_path), mapper), seconds


def refine_camera(
    result: SfmResult, comp: Component, model: CameraModel
) -> tuple[Component, float]:
    """A copy of ``comp`` whose shared camera becomes ``model`` (starting from its focal length and
    principal point, no distortion) and is refined, focal and distortion, with the poses and points
    by one global bundle adjustment over the same observations. Refining distortion from the pinhole
    solution is stable where mapping with it from scratch is not
    (docs/decisions.md#pipeline-pose-camera-model). Returns it and the seconds."""
    import pycolmap

    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(comp.rec)
    for cid, cam in list(rec.cameras.items()):
        new = pycolmap.Camera.create_from_model_name(
            cid, model, float(cam.mean_focal_length()), cam.width, cam.height
        )
        new.principal_point_x, new.principal_point_y = cam.principal_point_x, cam.principal_point_y
        if model == "OPENCV" and len(cam.params) == 4:  # keep PINHOLE's two focal lengths
            new.params = np.r_[np.asarray(cam.params, np.float64), np.zeros(4)]
        rec.cameras[cid] = new
    with _quiet():
        pycolmap.bundle_adjustment(rec, _lens_ba_options())
    return _component(rec, _verified_matches(result.db_path), comp.mapper), time.perf_counter() - t0


def _lens_ba_options():
    """A global bundle adjustment that refines the shared camera's focal length and distortion (not
    its principal point) with the poses and points."""
    import pycolmap

    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length = True
    o.refine_principal_point = False
    o.refine_extra_params = True
    o.print_summary = False
    return o


def retriangulate(result: SfmResult, comp: Component) -> tuple[Component, float]:
    """A copy of ``comp`` whose points are triangulated again from the database's matches with its
    (refined) camera and poses, then refined once more by a global bundle adjustment (focal length
    and distortion with the poses and points). The points of a map built with a pinhole camera were
    triangulated, and the observations near the border that the lens bent away from it rejected,
    with the wrong camera; a bundle adjustment over those alone still pulls the focal length along
    with the radial terms (docs/results/pipeline-modules.md#pose-camera-model). The database's
    camera becomes ``comp``'s (COLMAP's triangulator requires the two to agree). Returns it and the
    seconds."""
    import pycolmap

    t0 = time.perf_counter()
    sfm = result.options or SfmOptions()
    out_dir = result.work_dir / "mapper" / f"retriangulated-{comp.camera['model'].lower()}"
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = sfm.num_threads
    opts.ba_refine_principal_point = False
    pycolmap.set_random_seed(sfm.seed)
    _database_cameras_from(result.db_path, comp.rec)
    with _quiet():
        rec = pycolmap.triangulate_points(
            pycolmap.Reconstruction(comp.rec),
            str(result.db_path),
            str(result.image_dir),
            str(out_dir),
            clear_points=True,
            options=opts,
            refine_intrinsics=True,
        )
        pycolmap.bundle_adjustment(rec, _lens_ba_options())
    return _component(rec, _verified_matches(result.db_path), comp.mapper), time.perf_counter() - t0


def _database_cameras_from(db_path: Path, rec) -> None:
    """Give each camera of the database the model and values of the reconstruction's camera of the
    same id."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        for old in db.read_all_cameras():
            if old.camera_id not in rec.cameras:
                continue
            cam = rec.cameras[old.camera_id]
            new = pycolmap.Camera.create_from_model_name(
                old.camera_id, cam.model.name, float(cam.mean_focal_length()), old.width, old.height
            )
            new.params = np.asarray(cam.params, np.float64)
            new.has_prior_focal_length = old.has_prior_focal_length
            db.update_camera(new)
    finally:
        db.close()


def _set_database_camera(db_path: Path, camera: CameraSpec) -> None:
    """Give every camera of the database ``camera``'s model (and its start values, or the focal
    length and principal point it has now, with no distortion)."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        for old in db.read_all_cameras():
            new = pycolmap.Camera.create_from_model_name(
                old.camera_id, camera.model, float(old.mean_focal_length()), old.width, old.height
            )
            if camera.params is not None:
                new.params = np.asarray(camera.params, np.float64)
            else:
                new.principal_point_x, new.principal_point_y = (
                    old.principal_point_x,
                    old.principal_point_y,
                )
            new.has_prior_focal_length = old.has_prior_focal_length
            db.update_camera(new)
    finally:
        db.close()


def _map(
    db_path: Path, image_dir: Path, out_dir: Path, mapper: str, camera: CameraSpec, opts: SfmOptions
) -> dict:
    import pycolmap

    if mapper == "incremental":
        o = pycolmap.IncrementalPipelineOptions()
        o.random_seed = opts.seed
        o.num_threads = opts.num_threads
        o.ba_refine_focal_length = camera.refine_focal
        o.ba_refine_principal_point = False
        o.ba_refine_extra_params = camera.refine_extra
        return pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=o)
    o = pycolmap.GlobalPipelineOptions()
    o.random_seed = opts.seed
    o.num_threads = opts.num_threads
    ba = o.mapper.bundle_adjustment
    ba.refine_focal_length = camera.refine_focal
    ba.refine_principal_point = False
    ba.refine_extra_params = camera.refine_extra
    return pycolmap.global_mapping(db_path, image_dir, out_dir, options=o)


def _database_stats(db_path: Path) -> tuple[dict, int]:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        n_kp = {img.name: db.num_keypoints_for_image(img.image_id) for img in db.read_all_images()}
        pairs = 0
        geoms = db.read_two_view_geometries()
        for item in geoms[1] if isinstance(geoms, tuple) else geoms:
            inl = getattr(item, "inlier_matches", None)
            if inl is not None and len(inl) >= MIN_PAIR_INLIERS:
                pairs += 1
    except Exception as e:  # statistics only; never fail the run for them
        log.debug("database statistics unavailable: %s", e)
        n_kp, pairs = {}, 0
    finally:
        db.close()
    return n_kp, pairs


def _verified_matches(db_path: Path) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(name1, name2, uv1 [n, 2], uv2 [n, 2])`` pixel coordinates of the inlier matches of every
    verified pair with at least :data:`MIN_PAIR_INLIERS` of them."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    out = []
    try:
        images = {img.image_id: img.name for img in db.read_all_images()}
        keypoints = {i: np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64) for i in images}
        pair_ids, geoms = db.read_two_view_geometries()
        for pair_id, g in zip(pair_ids, geoms):
            inl = np.asarray(g.inlier_matches)
            if len(inl) < MIN_PAIR_INLIERS:
                continue
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            out.append((images[i1], images[i2], keypoints[i1][inl[:, 0]], keypoints[i2][inl[:, 1]]))
    except (
        RuntimeError,
        ValueError,
        KeyError,
        IndexError,
    ) as e:  # no evidence: no pairs (so nothing is trusted)
        log.warning("verified matches unavailable from %s: %s", db_path, e)
        out = []
    finally:
        db.close()
    return out


def _components(recs: dict, matches, mapper: str) -> list[Component]:
    return sorted(
        (_component(r, matches, mapper) for r in recs.values()), key=lambda c: -len(c.poses)
    )


def _view_stats(rec, img) -> ViewStats:
    errors, tracks = [], []
    for p2 in img.points2D:
        if p2.has_point3D():
            pt = rec.points3D[p2.point3D_id]
            errors.append(pt.error)
            tracks.append(pt.track.length())
    n = len(errors)
    return ViewStats(
        n, float(np.mean(tracks)) if n else 0.0, float(np.mean(errors)) if n else float("nan")
    )


def _component(rec, matches=(), mapper: str = "") -> Component:
    poses, views = {}, {}
    for image_id in rec.reg_image_ids():
        img = rec.image(image_id)
        if not img.has_pose:
            continue
        poses[img.name] = world_from_cam_opencv(
            np.asarray(img.cam_from_world().matrix(), np.float64)
        )
        views[img.name] = _view_stats(rec, img)
    pts = [(p.xyz, p.error, p.track.length()) for p in rec.points3D.values()]
    xyz = np.array([p[0] for p in pts], np.float64).reshape(-1, 3)
    err = np.array([p[1] for p in pts], np.float64)
    tl = np.array([p[2] for p in pts], np.int64)
    cam_of = {
        rec.image(i).name: rec.cameras[rec.image(i).camera_id]
        for i in rec.reg_image_ids()
        if rec.image(i).name in poses
    }
    pairs = []
    for n1, n2, uv1, uv2 in matches:
        if n1 in poses and n2 in poses:
            xy1 = np.asarray(cam_of[n1].cam_from_img(uv1), np.float64).reshape(-1, 2)
            xy2 = np.asarray(cam_of[n2].cam_from_img(uv2), np.float64).reshape(-1, 2)
            pairs.append(PairMatches(n1, n2, xy1, xy2))
    cameras = {n: _camera_dict(c) for n, c in cam_of.items()}
    ids = [c.camera_id for c in cam_of.values()] or list(rec.cameras)
    main_id = max(set(ids), key=ids.count)  # the camera of most registered views
    return Component(
        poses,
        xyz,
        err,
        tl,
        float(rec.compute_mean_reprojection_error()),
        _camera_dict(rec.cameras[main_id]),
        views,
        pairs,
        mapper,
        rec,
        cameras,
    )


def _camera_dict(cam) -> dict:
    return {
        "model": str(cam.model.name) if hasattr(cam.model, "name") else str(cam.model),
        "params": [float(x) for x in cam.params],
        "width": int(cam.width),
        "height": int(cam.height),
    }


def write_models(components: list[Component], sparse_dir: Path) -> None:
    """Write each component (largest first) to ``sparse_dir/<i>``, replacing what was there."""
    if sparse_dir.exists():
        shutil.rmtree(sparse_dir)
    for i, comp in enumerate(components):
        if comp.rec is not None:
            _write_model(comp.rec, sparse_dir / str(i))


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


class Reconstruction(NamedTuple):
    """What SfM and the checks decided, before anything is written to the dataset."""

    result: SfmResult  # the first map, its database and timings
    main: Component  # the kept reconstruction's main component
    mapper: str  # the mapper that built it
    camera_choice: dict  # the camera model and why (pose_report.json "camera_model")
    confidence: dict | None  # the per-view check (pose_report.json "confidence"); None when off
    mains: dict[str, Component]  # main component per mapper that produced an acceptable one
