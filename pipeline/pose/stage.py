"""The pose stage: recover cameras with COLMAP and, where the truth is known, say how wrong they are.

Input: a synth dataset (``transforms.json`` with true poses: used for scoring only, and for the
intrinsics with ``intrinsics="known"``) or any folder of PNG/JPG images.

Output (``OUT``), a dataset the nerf stage reads unchanged::

    transforms.json   recovered OpenGL camera-to-world poses of the registered views, intrinsics,
                      split lists (registered views only), aabb from the sparse points the cameras surround,
                      applied_transform / applied_scale (the normalisation, see below)
    meta.json         config, timings, versions, unregistered views, the Sim(3) to the truth
    pose_report.json  per-view errors against the truth and the summary (when the truth exists)
    images/, masks/   copies of the input images (and masks) the poses belong to
    colmap/database.db, colmap/sparse/0/{cameras,images,points3D}.bin, text/, points3D.ply

Normalisation: with ``p_colmap`` a point in COLMAP's frame, the output frame is
``p = applied_scale * (applied_transform @ [p_colmap, 1])``: ``applied_transform = [R | -R c]``
rotates the mean camera up vector onto +Z (our world up) about ``c``, the point nearest to all
optical axes, and ``applied_scale`` puts the farthest camera at distance 1.

``OUT`` is written under its :func:`~pipeline.core.fsutil.directory_lock` (a second pose run into it
is refused at once, naming the holder); an ``OUT`` that is a file is refused before anything is read.
Inputs SfM cannot pose are refused before COLMAP runs, with what is wrong: no image, a single one,
or views that are all the same picture (the camera did not move: there is no baseline).

Camera model (``camera_model``; one camera shared by all images, COLMAP ``CameraMode.SINGLE``):
``pinhole``, ``simple_radial`` (f, cx, cy, k1, mapped with it) or ``opencv`` (fx, fy, cx, cy, k1, k2,
p1, p2: the PINHOLE reconstruction's camera turned OPENCV and refined, with the poses and points, by
one bundle adjustment over the same observations; mapping with OPENCV from scratch is unstable);
``auto`` refines both RADIAL (one focal length, k1, k2: square pixels) and OPENCV the same way, takes
RADIAL unless OPENCV lowers its error by ``opencv_gain`` more, and keeps the distortion only when it
lowers the mean reprojection error by at least ``distortion_gain`` (a fraction); the errors and the choice are recorded
(``camera_model`` in pose_report.json and meta.json). A lens the images do not constrain (an object
in the middle of the frame: focal length and distance trade off against the radial term) leaves the
error unchanged, so ``auto`` keeps the pinhole there. Known intrinsics
(``intrinsics="known"``) are kept fixed, their distortion too: a transforms.json with k1..p2 gives a
fixed OPENCV camera (``auto``), and ``simple_radial`` / ``opencv`` with a distortion-free file refine
only the distortion.

Undistortion (``undistort``), when the recovered (or known) camera has distortion:

* ``images`` (default): every image (and mask) is resampled into the *undistorted pinhole* (same
  fl_x, fl_y, cx, cy, no distortion; :func:`~pipeline.core.distortion.undistort_image`, bilinear, the
  corners clamp to the edge), written as PNG, and transforms.json says ``"camera_model": "PINHOLE"``
  (the lens is kept under ``undistorted_from``): downstream sees a pinhole.
* ``rays``: the original images are copied unchanged and transforms.json carries
  ``"camera_model": "OPENCV"`` and all six keys ``k1 k2 k3 k4 p1 p2``: the nerf stage bends each ray
  through the lens (:class:`~pipeline.core.conventions.Pinhole` ``.distortion``). No resampling, so
  no blur, but every consumer must apply the distortion.

Blurry frames (``reject_blurry``; on by default for a bare folder of images, where a phone's motion
blur is likely, off for a dataset with transforms.json): a view whose sharpness (variance of the
Laplacian, :mod:`pipeline.pose.sharpness`) is below ``blur_min_ratio`` of its neighbours' median in
name order is not given to COLMAP; every view's score and verdict is in pose_report.json (``blur``).

Truth kept apart (``truth_dir``, ``nerflab pose --truth DIR``; synth's capture layout writes it as
``truth/``): the true cameras of the same views, matched by file stem, used only to score the poses
and the intrinsics (focal error in %, principal point error in px, k1 error), never to pose.

Pose confidence (``confidence``, on by default; :mod:`pipeline.pose.confidence`): a registered pose
is trusted only when the raw verified matches of the database fit it (epipolar agreement); the
other mapper maps the same database and is compared view by view (Sim(3)-aligned rotation and
centre differences). When the chosen mapper's reconstruction fails the check, the other one is kept
if it is better (more trusted views). Distrusted views are dropped from the dataset
(``distrusted="drop"``, the default: a wrong pose does more harm to a NeRF than a missing view) or
kept and marked ``"pose_trusted": false`` in transforms.json (``"flag"``). The per-view table is
``confidence`` in pose_report.json; the run fails, as for too few registered views, when fewer than
``min_registered`` of the views remain trusted with ``drop``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from pipeline.core.conventions import (
    Pinhole,
    checked_world_from_cam,
    focus_point,
    holdout_split,
    intrinsics_from_json,
    opengl_from_opencv,
)
from pipeline.core.distortion import CameraError, Distortion, check_invertible, undistort_image
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    package_versions,
    refuse_non_directory,
    write_json_atomic,
)
from pipeline.core.imageio import ImageError, read_image, write_png
from pipeline.core.sim3 import pose_errors, ransac_sim3, rotation_to_align

from . import confidence as conf
from .colmap import (
    CameraSpec,
    Component,
    SfmOptions,
    SfmResult,
    camera_spec_from_pinhole,
    pycolmap_version,
    refine_camera,
    remap,
    run_sfm,
    write_models,
)
from .sharpness import blurry_views, laplacian_variance

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SAME_PICTURE_MAX_DIFF = 1.5 / 255  # two views are the same picture when no pixel differs by more than one 8-bit step


class PoseError(NerflabError, RuntimeError):
    """The pose stage cannot produce a trustworthy dataset; the message says why and what helps."""


class NoKnownIntrinsicsError(PoseError):
    """Known intrinsics were asked for, and the input has none."""


HELP = ("what usually helps: more texture on the object, more views (or higher resolution), "
        "exhaustive matching, or the other mapper (global or incremental)")


@dataclass(frozen=True)
class PoseConfig:
    mapper: Literal["global", "incremental"] = "global"  # the mapper asked for (the check may fall back to the other)
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    intrinsics: Literal["known", "estimate"] = "known"  # known: the fixed camera of transforms.json (its distortion too)
    camera_model: Literal["auto", "pinhole", "simple_radial", "opencv"] = "auto"  # the shared camera (module docstring)
    distortion_gain: float = 0.15  # auto keeps distortion when it lowers the mean reprojection error by this fraction
    opencv_gain: float = 0.03  # auto takes OPENCV over RADIAL when its error is lower by this fraction
    undistort: Literal["images", "rays"] = "images"  # how a lens with distortion reaches the nerf stage (docstring)
    reject_blurry: bool | None = None  # drop blurry views before matching; None: on for a bare folder of images
    blur_min_ratio: float = 0.55  # blurry: sharpness below this fraction of the neighbours' median
    confidence: bool = True  # the truth-free pose check (and the second mapper it needs)
    distrusted: Literal["drop", "flag"] = "drop"  # what happens to a view the check does not trust
    check: conf.ConfidenceConfig = field(default_factory=conf.ConfidenceConfig)  # thresholds of the check
    seed: int = 0
    min_registered: float = 0.9  # fail when fewer than this fraction of views register
    max_rotation_deg: float = 2.0  # a view is correct when its rotation error is below this ...
    max_centre_error: float = 0.05  # ... and its centre error below this fraction of the scene radius
    aabb_percentile: float = 1.0  # sparse points outside these percentiles per axis are ignored
    aabb_margin: float = 0.25  # the box grows by this fraction of its size per side (sides that few
    # cameras see carry few points: a tight box cut the bottom of the default blob, 19 dB on a low view)


@dataclass
class Frame:
    name: str  # file name given to COLMAP
    sfm_path: Path  # image COLMAP reads
    image_rel: str  # path of the image in the output dataset
    src_image: Path  # image copied into the output dataset
    mask_src: Path | None
    true_pose: np.ndarray | None  # OpenGL camera-to-world, when known
    split: str


def _check_image(path: Path) -> np.ndarray:
    """An input image ``[h, w, c]``, decoded in full by the one reader the nerf stage uses too (so an
    image it cannot read, or of a mode it refuses, fails here and not after SfM)."""
    try:
        return read_image(path)
    except ImageError as e:
        raise PoseError(str(e)) from e


def same_picture(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two decoded views are the same picture: same shape, no pixel apart by more than
    :data:`SAME_PICTURE_MAX_DIFF`."""
    return a.shape == b.shape and float(np.max(np.abs(a - b), initial=0.0)) <= SAME_PICTURE_MAX_DIFF


def discover(data_dir: Path) -> tuple[list[Frame], dict | None, dict]:
    """Frames, the input transforms.json (or None), and the input meta.json ({} if absent)."""
    if not data_dir.is_dir():
        raise PoseError(f"{data_dir}: input directory not found")
    tj = data_dir / "transforms.json"
    meta = json.loads((data_dir / "meta.json").read_text()) if (data_dir / "meta.json").is_file() else {}
    if tj.is_file():
        try:
            t = json.loads(tj.read_text())
        except ValueError as e:
            raise PoseError(f"{tj}: not valid JSON: {e}") from e
        split_of = {}
        for s in ("train", "val", "test"):
            for n in t.get(f"{s}_filenames", []) or []:
                split_of[n] = s
        frames = []
        for k, f in enumerate(t.get("frames", [])):
            img = data_dir / f["file_path"]
            sfm = data_dir / f.get("white_file_path", f["file_path"])
            where = f"{tj}: frame {k} ({f['file_path']})"
            pose = checked_world_from_cam(f["transform_matrix"], where) if "transform_matrix" in f else None
            mask = data_dir / f["mask_path"] if f.get("mask_path") else None
            frames.append(Frame(sfm.name, sfm, f["file_path"], img, mask, pose, split_of.get(f["file_path"], f.get("split", "train"))))
        sfm_dirs = {fr.sfm_path.parent for fr in frames}
        if len(sfm_dirs) > 1:
            raise PoseError(f"{tj}: images live in several folders {sorted(map(str, sfm_dirs))}; COLMAP needs one")
        return frames, t, meta
    folder = data_dir / "images" if (data_dir / "images").is_dir() else data_dir
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    frames = [Frame(p.name, p, f"images/{p.name}", p, None, None, holdout_split(i, len(paths)))  # nothing names splits
              for i, p in enumerate(paths)]
    return frames, None, meta


def truth_apart(truth_dir: Path, frames: list[Frame]) -> tuple[dict, dict]:
    """The truth kept apart from the images (``truth_dir/transforms.json``, as synth's capture layout
    writes it in ``truth/``): each frame whose file stem matches a truth frame gets its true pose,
    for scoring only (views it lacks leave the run unscored). Returns the truth's transforms.json
    and meta.json ({} when absent).

    Raises:
        PoseError: no transforms.json in ``truth_dir``, or one that is not valid JSON.
    """
    tj = truth_dir / "transforms.json"
    if not tj.is_file():
        raise PoseError(f"{truth_dir}: no transforms.json with the true cameras (the truth to score against)")
    try:
        t = json.loads(tj.read_text())
        meta = json.loads((tj.parent / "meta.json").read_text()) if (tj.parent / "meta.json").is_file() else {}
    except ValueError as e:
        raise PoseError(f"{tj}: not valid JSON: {e}") from e
    poses = {Path(f["file_path"]).stem: checked_world_from_cam(f["transform_matrix"], f"{tj}: frame {k} ({f['file_path']})")
             for k, f in enumerate(t.get("frames", [])) if "transform_matrix" in f}
    for fr in frames:
        fr.true_pose = poses.get(Path(fr.name).stem)
    return t, meta


def normalisation(world_from_cam_gl: np.ndarray) -> tuple[np.ndarray, float]:
    """``(applied_transform [3, 4], applied_scale)``: mean up -> +Z about the focus point; unit radius."""
    up = world_from_cam_gl[:, :3, 1].mean(0)
    r = rotation_to_align(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
    c = focus_point(world_from_cam_gl)
    transform = np.concatenate([r, (-r @ c)[:, None]], 1)
    centres = world_from_cam_gl[:, :3, 3] @ r.T + transform[:, 3]
    scale = 1.0 / max(float(np.linalg.norm(centres, axis=1).max()), 1e-12)
    return transform, scale


def apply_normalisation(world_from_cam_gl: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    m = np.array(world_from_cam_gl, copy=True)
    m[:, :3, :3] = transform[:, :3] @ m[:, :3, :3]
    m[:, :3, 3] = scale * (m[:, :3, 3] @ transform[:, :3].T + transform[:, 3])
    return m


def points_near_cameras(points: np.ndarray, poses: np.ndarray, min_points: int = 10) -> np.ndarray:
    """``[m, 3]`` the sparse points (output frame: the cameras' focus at the origin) no farther from
    the origin than the cameras' median distance: the region the cameras surround. An object in
    empty space keeps all its points; a capture of an object on a ground under a sky drops the ground
    and the sky far away (SIFT finds them too), which would otherwise stretch the box to hundreds of
    times the cameras' spread. All points when fewer than ``min_points`` are that near."""
    radius = float(np.median(np.linalg.norm(poses[:, :3, 3], axis=1)))
    near = np.linalg.norm(points, axis=1) <= radius
    return points[near] if near.sum() >= min_points else points


def robust_aabb(points: np.ndarray, percentile: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.percentile(points, percentile, axis=0)
    hi = np.percentile(points, 100 - percentile, axis=0)
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def score(est: dict[str, np.ndarray], truth: dict[str, np.ndarray], all_names: list[str], scene_radius: float,
          cfg: PoseConfig, seed: int = 0) -> dict:
    """Align estimated to true camera centres with a robust Sim(3) and score every view."""
    names = [n for n in all_names if n in est]
    src = np.stack([est[n][:3, 3] for n in names])
    dst = np.stack([truth[n][:3, 3] for n in names])
    if len(names) < 3:
        return {"aligned": False, "reason": f"only {len(names)} registered views; need 3 to align"}
    sim, inliers = ransac_sim3(src, dst, threshold=2 * cfg.max_centre_error * scene_radius, seed=seed)
    aligned = sim.apply_pose(np.stack([est[n] for n in names]))
    rot, dist = pose_errors(aligned, np.stack([truth[n] for n in names]))
    rel = dist / scene_radius
    views = []
    for i, n in enumerate(names):
        views.append({"name": n, "registered": True, "rotation_error_deg": float(rot[i]), "centre_error": float(rel[i]),
                      "correct": bool(rot[i] < cfg.max_rotation_deg and rel[i] < cfg.max_centre_error),
                      "alignment_inlier": bool(inliers[i])})
    for n in all_names:
        if n not in est:
            views.append({"name": n, "registered": False, "correct": False})
    n_all = len(all_names)
    correct = sum(v["correct"] for v in views)
    return {
        "aligned": True,
        "scene_radius": scene_radius,
        "sim3_true_from_recon": sim.to_dict(),
        "sim3_recon_from_true": sim.inverse().to_dict(),
        "thresholds": {"rotation_deg": cfg.max_rotation_deg, "centre_error_fraction": cfg.max_centre_error},
        "views": views,
        "summary": {
            "n_views": n_all, "n_registered": len(names), "registration_rate": len(names) / n_all,
            "n_correct": correct, "correct_rate": correct / n_all,
            "rotation_error_deg": {"mean": float(rot.mean()), "median": float(np.median(rot)), "max": float(rot.max())},
            "centre_error": {"mean": float(rel.mean()), "median": float(np.median(rel)), "max": float(rel.max())},
        },
    }


@dataclass(frozen=True)
class PoseInput:
    """The input directory as read and checked before SfM starts (nothing is written yet)."""

    data_dir: Path  # the input directory
    frames: list[Frame]  # every view, in input order
    transforms: dict | None  # the input transforms.json (None: a plain folder of images)
    meta: dict  # the input meta.json ({} if absent)
    intrinsics: Pinhole | None  # known intrinsics (and distortion) to keep fixed, or None to estimate them
    blur: list[dict] = field(default_factory=list)  # every input view's sharpness and verdict ([] when not checked)
    rejected: list[dict] = field(default_factory=list)  # views not given to COLMAP: {"name", "reason"}
    truth: dict | None = None  # the truth's transforms.json kept apart (a bare folder's truth/), for scoring only
    truth_meta: dict = field(default_factory=dict)  # its meta.json
    truth_dir: Path | None = None  # where that truth lives (meta.json "truth": the eval stage scores against it)

    @property
    def names(self) -> list[str]:
        """The file names given to COLMAP, in input order."""
        return [fr.name for fr in self.frames]

    @property
    def sfm_dir(self) -> Path:
        """The one folder COLMAP reads the images from."""
        return self.frames[0].sfm_path.parent


class Normalised(NamedTuple):
    """The main component in the output frame (see the module docstring)."""

    poses: np.ndarray  # [n_registered, 4, 4] OpenGL world_from_cam of the registered views, input order
    transform: np.ndarray  # [3, 4] applied_transform
    scale: float  # applied_scale
    aabb_lo: np.ndarray  # [3] lower corner of the robust box around the sparse points
    aabb_hi: np.ndarray  # [3] upper corner


def check_view_count(data_dir: Path, frames: list[Frame]) -> None:
    """Refuse inputs SfM cannot pose: no images, or a single one."""
    if not frames:
        raise PoseError(f"{data_dir}: no images (PNG or JPG) found")
    if len(frames) < 2:
        raise PoseError(f"{data_dir}: a single image cannot be posed; SfM needs at least 2 views "
                        "(in practice 20 or more around an object)")


def known_intrinsics(data_dir: Path, transforms: dict | None, sizes: dict[str, tuple[int, int]]) -> Pinhole:
    """The PINHOLE camera of transforms.json for images of one size ``sizes`` (name -> (w, h))."""
    if transforms is None or "fl_x" not in transforms and "camera_angle_x" not in transforms:
        raise NoKnownIntrinsicsError(f"{data_dir}: known intrinsics need a transforms.json with fl_x/fl_y/cx/cy "
                                     "or camera_angle_x; estimate them instead")
    distinct = set(sizes.values())
    if len(distinct) > 1:
        raise PoseError(f"{data_dir}: images have different sizes {sorted(distinct)}; known intrinsics need one size")
    w, h = next(iter(distinct))
    t = transforms
    if (int(t.get("w", w)), int(t.get("h", h))) != (w, h):  # refused, not resized: the images may be crops
        raise PoseError(f"{data_dir}: transforms.json says {t.get('w')}x{t.get('h')} but the images are {w}x{h}")
    return intrinsics_from_json(t, None, w, h, str(data_dir / "transforms.json"))


def prepare_input(data_dir: Path, cfg: PoseConfig, truth_dir: Path | None = None) -> PoseInput:
    """Discover the views of ``data_dir`` and check everything SfM needs before it runs; with
    ``truth_dir``, the true cameras kept apart (:func:`truth_apart`)."""
    frames, transforms, meta = discover(data_dir)
    check_view_count(data_dir, frames)
    truth, truth_meta = truth_apart(Path(truth_dir), frames) if truth_dir is not None else (None, {})
    sizes, first, n_same = {}, None, 0  # n_same: views that are the same picture as the first
    check_blur = cfg.reject_blurry if cfg.reject_blurry is not None else transforms is None
    sharpness = []
    for fr in frames:
        img = _check_image(fr.sfm_path)
        sizes[fr.name] = (img.shape[1], img.shape[0])
        if check_blur:
            sharpness.append(laplacian_variance(img))
        if first is None:
            first = img  # only the first is kept: every other is compared with it and dropped
        else:
            n_same += same_picture(first, img)
    intr = known_intrinsics(data_dir, transforms, sizes) if cfg.intrinsics == "known" else None
    names = [fr.name for fr in frames]
    if len(set(names)) != len(names):
        raise PoseError(f"{data_dir}: image file names are not unique")
    if n_same == len(frames) - 1:
        raise PoseError(f"{data_dir}: all {len(frames)} views are the same picture ({frames[0].name} and every "
                        f"other differ by at most one 8-bit step per pixel): the camera did not move, so there is "
                        "no baseline to triangulate from; capture the object from different positions")
    blur = blurry_views(names, sharpness, cfg.blur_min_ratio) if check_blur else []
    rejected = [{"name": b["name"], "reason": b["reason"]} for b in blur if not b["kept"]]
    if rejected:
        out = {r["name"] for r in rejected}
        log.info("%s: %d blurry views not given to COLMAP: %s", data_dir, len(out), sorted(out))
        frames = [fr for fr in frames if fr.name not in out]
        if len(frames) < 2:
            raise PoseError(f"{data_dir}: {len(rejected)} of {len(names)} views are blurry ({rejected[0]['reason']}); "
                            "too few sharp views remain; retake them, or turn the check off (reject_blurry=False)")
    return PoseInput(data_dir, frames, transforms, meta, intr, blur, rejected, truth, truth_meta,
                     Path(truth_dir) if truth_dir is not None else None)


def sfm_options(cfg: PoseConfig, intrinsics: Pinhole | None) -> SfmOptions:
    return SfmOptions(mapper=cfg.mapper, matcher=cfg.matcher, intrinsics=intrinsics, seed=cfg.seed)


def main_component(result: SfmResult, inp: PoseInput, cfg: PoseConfig) -> Component:
    """The largest reconstruction, refused when it split or registered too few of the views."""
    comps = [c for c in result.components if c.poses]
    if not comps:
        raise PoseError(f"{inp.data_dir}: COLMAP registered no views ({cfg.mapper} mapper, {result.n_verified_pairs} "
                        f"verified image pairs); {HELP}")
    main = comps[0]
    others = [len(c.poses) for c in comps[1:] if len(c.poses) >= 3]
    if others:
        raise PoseError(f"{inp.data_dir}: the reconstruction split into {1 + len(others)} components "
                        f"(sizes {[len(main.poses)] + others}); {HELP}")
    names = inp.names
    unregistered = unregistered_names(main, names)
    rate = registration_rate(main, names)
    if rate < cfg.min_registered:
        raise PoseError(f"{inp.data_dir}: only {len(main.poses)} of {len(names)} views registered "
                        f"({rate:.0%} < {cfg.min_registered:.0%}); unregistered: {unregistered[:10]}"
                        f"{' ...' if len(unregistered) > 10 else ''}; {HELP}")
    return main


def unregistered_names(main: Component, names: list[str]) -> list[str]:
    return [n for n in names if n not in main.poses]


def registration_rate(main: Component, names: list[str]) -> float:
    return len(main.poses) / len(names)


def normalise(main: Component, registered: list[Frame], cfg: PoseConfig, data_dir: Path) -> Normalised:
    """Poses and the sparse points' box in the output frame (mean up on +Z, unit camera radius)."""
    gl = np.stack([opengl_from_opencv(main.poses[fr.name]) for fr in registered])
    transform, scale = normalisation(gl)
    poses_out = apply_normalisation(gl, transform, scale)
    pts = main.points[(main.track_lengths >= 2)] if len(main.points) else main.points
    pts_out = scale * (pts @ transform[:, :3].T + transform[:, 3])
    if len(pts_out) < 10:
        raise PoseError(f"{data_dir}: only {len(pts_out)} sparse points; cannot bound the scene; {HELP}")
    lo, hi = robust_aabb(points_near_cameras(pts_out, poses_out), cfg.aabb_percentile, cfg.aabb_margin)
    return Normalised(poses_out, transform, scale, lo, hi)



def pinhole_from_colmap_camera(camera: dict) -> Pinhole:
    """A COLMAP camera (PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV) as a :class:`Pinhole`
    carrying its distortion."""
    p, model = camera["params"], camera["model"]
    single = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if single else (p[0], p[1], p[2], p[3])
    return Pinhole(fx, fy, cx, cy, camera["width"], camera["height"], Distortion.from_colmap(model, p))


_MODEL_OF = {"auto": None, "pinhole": "PINHOLE", "simple_radial": "SIMPLE_RADIAL", "opencv": "OPENCV"}


def initial_camera(inp: PoseInput, cfg: PoseConfig) -> CameraSpec:
    """The shared camera of the first map: known intrinsics fixed (their distortion too), else the
    asked-for model estimated (PINHOLE first for ``auto``).

    Raises:
        PoseError: known intrinsics that the asked-for model cannot hold, naming transforms.json.
    """
    model = _MODEL_OF[cfg.camera_model]
    k = inp.intrinsics
    if k is None:
        # one focal length (square pixels, as every phone and camera has): a free aspect ratio drifted to
        # fx/fy 8 % apart on a 128 px capture; OPENCV and RADIAL are refined after (see choose_camera_model)
        return CameraSpec("SIMPLE_RADIAL" if model == "SIMPLE_RADIAL" else "SIMPLE_PINHOLE")
    try:
        if model is None or (model == "OPENCV" and not k.distortion.is_identity):
            return camera_spec_from_pinhole(k)
        if not k.distortion.is_identity:
            raise ValueError(f"camera_model={cfg.camera_model!r} would drop the known distortion "
                             f"{k.distortion.as_json()}; use 'auto' or 'opencv'")
        return camera_spec_from_pinhole(k, model, refine_extra=model != "PINHOLE")
    except ValueError as e:
        raise PoseError(f"{inp.data_dir / 'transforms.json'}: {e}") from e


def choose_camera_model(result: SfmResult, inp: PoseInput, cfg: PoseConfig,
                        spec: CameraSpec) -> tuple[list[Component], CameraSpec, dict]:
    """The camera model from the data (without known intrinsics): ``opencv`` and ``auto`` refine OPENCV
    (k1, k2, p1, p2 and the focal lengths) by bundle adjustment of the PINHOLE reconstruction over
    the same observations (:func:`~pipeline.pose.colmap.refine_camera`); ``auto`` keeps it only when
    the mean reprojection error drops by at least ``distortion_gain``. Returns the components kept
    (the refined one replaces the main component), the camera the second mapper uses (the refined
    lens, fixed) and the record of the choice."""
    choice = {"requested": cfg.camera_model, "model": spec.model,
              "fixed": not (spec.refine_focal or spec.refine_extra)}
    if inp.intrinsics is not None:
        choice["reason"] = ("known intrinsics from transforms.json, kept fixed" if cfg.camera_model == "auto"
                            else f"asked for {cfg.camera_model}, starting from the known intrinsics (focal fixed)")
        return result.components, spec, choice
    if cfg.camera_model not in ("auto", "opencv"):
        choice["reason"] = f"asked for {cfg.camera_model}"
        return result.components, spec, choice
    base = next((c for c in result.components if c.poses), None)
    if base is None or base.rec is None:
        choice["reason"] = "nothing registered with PINHOLE: no distortion to refine"
        return result.components, spec, choice
    ea = base.mean_reprojection_error
    refined, errors = {}, {"PINHOLE": ea}
    for model in ("RADIAL", "OPENCV") if cfg.camera_model == "auto" else ("OPENCV",):
        refined[model], seconds = refine_camera(result, base, model)
        result.timings[f"refine_{model.lower()}_s"] = seconds
        errors[model] = refined[model].mean_reprojection_error
    # RADIAL (one focal length, k1, k2) unless OPENCV's two focal lengths and tangential terms fit
    # materially better: more parameters than the data pins down trade focal length against distortion
    best = "OPENCV" if "RADIAL" not in errors or errors["OPENCV"] <= (1 - cfg.opencv_gain) * errors["RADIAL"] else "RADIAL"
    eb = errors[best]
    keep = cfg.camera_model == "opencv" or eb <= (1 - cfg.distortion_gain) * ea
    d = Distortion.from_colmap(best, refined[best].camera["params"])
    choice.update(model=best if keep else "PINHOLE", distortion_refined=d.as_json(),
                  mean_reprojection_error_px=errors,
                  reason=(f"{best} refined by bundle adjustment gives a mean reprojection error of {_px(eb)} against "
                          f"{_px(ea)} for PINHOLE ({eb / ea - 1:+.0%})" + (
                              "; asked for opencv" if cfg.camera_model == "opencv" else
                              f" (OPENCV {_px(errors['OPENCV'])}: kept over RADIAL only {cfg.opencv_gain:.0%} lower); "
                              f"distortion is kept when the error drops by at least {cfg.distortion_gain:.0%}: "
                              f"{'kept' if keep else 'not kept'}")))
    if not keep:
        return result.components, spec, choice
    comps = [refined[best]] + [c for c in result.components if c is not base]
    return comps, CameraSpec(best, tuple(refined[best].camera["params"]), refine_focal=False, refine_extra=False), choice


def _px(e: float | None) -> str:
    return "n/a" if e is None else f"{e:.3f} px"


class Reconstruction(NamedTuple):
    """What SfM and the checks decided, before anything is written to the dataset."""

    result: SfmResult  # the first map, its database and timings
    main: Component  # the kept reconstruction's main component
    mapper: str  # the mapper that built it
    camera_choice: dict  # the camera model and why (pose_report.json "camera_model")
    confidence: dict | None  # the per-view check (pose_report.json "confidence"); None when off
    mains: dict[str, Component]  # main component per mapper that produced an acceptable one


def reconstruct(inp: PoseInput, cfg: PoseConfig, work: Path) -> Reconstruction:
    """Extract, match and map (:func:`run_sfm`), choose the camera model, then check the poses against
    the database's matches and fall back to the other mapper when the chosen one fails the check."""
    spec = initial_camera(inp, cfg)
    result = run_sfm(inp.sfm_dir, inp.names, work, SfmOptions(mapper=cfg.mapper, matcher=cfg.matcher,
                                                              intrinsics=inp.intrinsics, seed=cfg.seed, camera=spec))
    comps, spec, choice = choose_camera_model(result, inp, cfg, spec)
    choice["chosen"] = choice["model"]  # the name the capture study reads
    if not cfg.confidence:
        main = main_component(SfmResult(comps, n_verified_pairs=result.n_verified_pairs), inp, cfg)
        if comps is not result.components:
            write_models(comps, work / "sparse")
        return Reconstruction(result, main, cfg.mapper, choice, None, {cfg.mapper: main})
    other = "incremental" if cfg.mapper == "global" else "global"
    mains, errors = {}, {}
    try:
        other_comps, seconds = remap(result, other, spec)
        result.timings[f"map_{other}_s"] = seconds
    except RuntimeError as e:  # the check goes on with the one reconstruction it has
        other_comps, errors[other] = [], PoseError(f"the {other} mapper failed: {e}")
    by_mapper = {cfg.mapper: comps, other: other_comps}
    for m, cs in by_mapper.items():
        try:
            mains[m] = main_component(SfmResult(cs, n_verified_pairs=result.n_verified_pairs), inp,
                                      dataclasses.replace(cfg, mapper=m))
        except PoseError as e:
            errors.setdefault(m, e)
    if not mains:
        raise errors[cfg.mapper]
    n = len(inp.names)
    t0 = time.perf_counter()
    assessed = {m: conf.assess(m, c.poses, c.pairs, c.mean_focal_px, n, cfg.check) for m, c in mains.items()}
    kept, why = _keep(cfg.mapper, other, assessed, errors)
    alt = other if kept == cfg.mapper else cfg.mapper
    agreement = conf.mapper_agreement(mains[kept].poses, mains[alt].poses, cfg.seed) if alt in mains else {}
    verdicts = conf.verdicts(assessed[kept], assessed.get(alt), agreement, cfg.check)
    result.timings["confidence_check_s"] = time.perf_counter() - t0
    if kept != cfg.mapper:
        log.warning("%s: %s", inp.data_dir, why)
    write_models(by_mapper[kept], work / "sparse")
    table = confidence_record(cfg, kept, alt, why, assessed, errors, mains, agreement, verdicts)
    return Reconstruction(result, mains[kept], kept, choice, table, mains)


def _keep(asked: str, other: str, assessed: dict[str, conf.Assessment], errors: dict[str, PoseError]) -> tuple[str, str]:
    """The mapper whose reconstruction is kept, and why (truth-free)."""
    if asked not in assessed:
        return other, f"the {asked} mapper's reconstruction was refused ({errors[asked]}); the {other} mapper's is kept"
    a = assessed[asked]
    if a.passed:
        return asked, (f"the {asked} mapper passes the check ({a.n_trusted} of {a.n_views} views trusted)")
    if other not in assessed:
        return asked, (f"the {asked} mapper fails the check ({a.n_trusted} of {a.n_views} views trusted) and the "
                       f"{other} mapper's reconstruction was refused ({errors[other]}); the {asked} mapper's is kept")
    b = assessed[other]
    best = conf.better(a, b)
    return best.mapper, (f"the {asked} mapper fails the check ({a.n_trusted} of {a.n_views} views trusted, median "
                         f"epipolar agreement {a.median_agreement:.0%}); the {other} mapper has {b.n_trusted} trusted "
                         f"(median {b.median_agreement:.0%}): the {best.mapper} mapper's reconstruction is kept")


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def confidence_record(cfg: PoseConfig, kept: str, alt: str, why: str, assessed: dict[str, conf.Assessment],
                      errors: dict[str, PoseError], mains: dict[str, Component], agreement: dict[str, dict],
                      verdicts: dict[str, dict]) -> dict:
    """pose_report.json ``confidence``: the decision, each mapper's summary and one row per registered view."""
    a = assessed[kept]
    rows = []
    for name, v in a.views.items():
        st = mains[kept].views.get(name)
        ag = agreement.get(name, {})
        other_view = assessed[alt].views.get(name, {}) if alt in assessed else {}
        rows.append({"name": name, "verdict": verdicts[name]["verdict"], "reason": verdicts[name]["reason"],
                     "epipolar_agreement": v["agreement"], "n_pairs": v["n_pairs"], "n_matches": v["n_matches"],
                     "n_points3D": st.n_points3D if st else None,
                     "mean_track_length": _num(st.mean_track_length) if st else None,
                     "mean_reprojection_error_px": _num(st.mean_reprojection_error_px) if st else None,
                     f"{alt}_epipolar_agreement": other_view.get("agreement"),
                     f"{alt}_rotation_diff_deg": ag.get("rotation_diff_deg"), f"{alt}_centre_diff": ag.get("centre_diff")})
    flagged = [r["name"] for r in rows if r["verdict"] == "flagged"]
    return {"enabled": True, "method": "epipolar agreement of the database's verified matches with the recovered "
                                       "poses, and the other mapper on the same database (pipeline/pose/confidence.py)",
            "thresholds": asdict(cfg.check), "requested_mapper": cfg.mapper, "kept_mapper": kept,
            "fallback": kept != cfg.mapper, "decision": why,
            "verdict": "trusted" if a.passed else "flagged",
            "mappers": {m: s.summary() for m, s in assessed.items()} | {m: {"mapper": m, "refused": str(e)}
                                                                         for m, e in errors.items()},
            "n_trusted": len(rows) - len(flagged), "n_flagged": len(flagged), "flagged": flagged,
            "distrusted": cfg.distrusted, "views": rows}


def split_lists(out_frames: list[dict]) -> dict[str, list[str]]:
    """``{"train": [file_path, ...], "val": [...], "test": [...]}`` of the output frames."""
    return {s: [f["file_path"] for f in out_frames if f["split"] == s] for s in ("train", "val", "test")}


def _undistorted_copy(src: Path, dst: Path, cam: Pinhole) -> None:
    """``src`` resampled into ``cam``'s undistorted pinhole, written to ``dst`` (PNG)."""
    img = _check_image(src)
    out = undistort_image(img, cam, cam.distortion)
    if img.ndim == 3 and img.shape[2] == 3 and np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2]):
        out = out[..., 0]  # a grey mask stays grey
    write_png(dst, np.clip(out, 0.0, 1.0))


def copy_views(tmp: Path, registered: list[Frame], poses: np.ndarray, cam: Pinhole | None = None,
               untrusted: set[str] = frozenset()) -> list[dict]:
    """Copy the registered images (and masks) into ``tmp``; their transforms.json frames. With ``cam``
    (a camera with distortion, ``undistort="images"``), each image and mask is undistorted into PNG."""
    out_frames = []
    for fr, pose in zip(registered, poses):
        rel = fr.image_rel if cam is None else str(Path(fr.image_rel).with_suffix(".png"))
        dst = tmp / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if cam is None:
            shutil.copy2(fr.src_image, dst)
        else:
            _undistorted_copy(fr.src_image, dst, cam)
        entry = {"file_path": rel, "transform_matrix": pose.tolist(), "colmap_name": fr.name, "split": fr.split}
        if fr.name in untrusted:
            entry["pose_trusted"] = False
        if fr.mask_src is not None and fr.mask_src.is_file():
            mrel = f"masks/{fr.mask_src.name}" if cam is None else f"masks/{Path(fr.mask_src.name).with_suffix('.png')}"
            (tmp / "masks").mkdir(exist_ok=True)
            if cam is None:
                shutil.copy2(fr.mask_src, tmp / mrel)
            else:
                _undistorted_copy(fr.mask_src, tmp / mrel, cam)
            entry["mask_path"] = mrel
        out_frames.append(entry)
    return out_frames


def output_transforms(inp: PoseInput, cam: Pinhole, norm: Normalised, out_frames: list[dict],
                      undistort: str = "images") -> dict:
    """The output transforms.json (the layout is documented in the module docstring)."""
    png = inp.frames[0].src_image.suffix == ".png"
    lens = {}
    if not cam.distortion.is_identity:
        lens = ({"camera_model": "OPENCV", **cam.distortion.as_json()} if undistort == "rays" else
                {"undistorted_from": {"camera_model": "OPENCV", **cam.distortion.as_json()}})
    return {
        "camera_model": "PINHOLE", "fl_x": cam.fl_x, "fl_y": cam.fl_y, "cx": cam.cx, "cy": cam.cy,
        "w": cam.w, "h": cam.h, "camera_angle_x": cam.camera_angle_x, **lens,
        "aabb": [norm.aabb_lo.tolist(), norm.aabb_hi.tolist()],
        "aabb_source": "sfm_points",  # a box around sparse points: the nerf stage prefers silhouettes
        "applied_transform": norm.transform.tolist(), "applied_scale": norm.scale,
        "background": (inp.transforms or {}).get("background", "transparent" if png else "visible"),
        "frames": out_frames,
        **{f"{s}_filenames": v for s, v in split_lists(out_frames).items()},
    }


def write_dataset(tmp: Path, inp: PoseInput, registered: list[Frame], norm: Normalised, cam: Pinhole,
                  undistort: str = "images", untrusted: set[str] = frozenset()) -> None:
    """The dataset the nerf stage reads: the registered images (and masks) and transforms.json."""
    resample = cam if (undistort == "images" and not cam.distortion.is_identity) else None
    out_frames = copy_views(tmp, registered, norm.poses, resample, untrusted)
    if not split_lists(out_frames)["train"]:
        raise PoseError(f"{inp.data_dir}: no training view registered; {HELP}")
    write_json_atomic(tmp / "transforms.json", output_transforms(inp, cam, norm, out_frames, undistort))


def sfm_report(inp: PoseInput, cfg: PoseConfig, result: SfmResult, main: Component, registered: list[Frame]) -> dict:
    """pose_report.json without the scores against the truth: what SfM found and how long it took."""
    names = inp.names
    keypoints = list(result.n_keypoints.values())
    return {"stage": "pose", "data_dir": str(inp.data_dir.resolve()), "config": asdict(cfg),
            "n_views": len(names), "n_registered": len(registered), "registration_rate": registration_rate(main, names),
            "unregistered": unregistered_names(main, names), "n_points3D": len(main.points),
            "mean_reprojection_error_px": main.mean_reprojection_error,
            "mean_track_length": float(main.track_lengths.mean()) if len(main.track_lengths) else 0.0,
            "n_verified_pairs": result.n_verified_pairs,
            "keypoints_per_image_median": float(np.median(keypoints)) if keypoints else None,
            "camera": main.camera, "timings": dict(result.timings)}


def truth_scene_radius(truth_poses: np.ndarray, meta: dict) -> tuple[float, str]:
    """The scene radius errors are measured in, and where it came from."""
    if meta.get("scene_radius"):
        return float(meta["scene_radius"]), "synth meta.json scene_radius"
    radius = np.median(np.linalg.norm(truth_poses[:, :3, 3] - focus_point(truth_poses), axis=1))
    return float(radius), "median camera distance to the focus point"



def truth_camera(inp: PoseInput) -> Pinhole | None:
    """The true camera of a dataset whose transforms.json carries one (fl_x.. or camera_angle_x, and
    k1..p2 for a distorted one), at the size of its images; None otherwise."""
    t = inp.transforms or inp.truth
    if not t or ("fl_x" not in t and "camera_angle_x" not in t) or "w" not in t or "h" not in t:
        return None
    try:
        return intrinsics_from_json(t, None, int(t["w"]), int(t["h"]), "the truth's transforms.json")
    except CameraError:
        return None


def intrinsics_errors(est: Pinhole, true: Pinhole) -> dict:
    """Focal errors in % of the true focal, principal point error in pixels, and the distortion's k1
    error (relative to the true k1 where it is not 0) of ``est`` against ``true``."""
    k1e, k1t = est.distortion.k1, true.distortion.k1
    fx, fy = 100.0 * (est.fl_x / true.fl_x - 1.0), 100.0 * (est.fl_y / true.fl_y - 1.0)
    rel = abs(k1e - k1t) / abs(k1t) if k1t else None
    return {"focal_error_pct": (fx + fy) / 2, "focal_error_pct_xy": {"x": fx, "y": fy},
            "principal_point_error_px": float(np.hypot(est.cx - true.cx, est.cy - true.cy)),
            "k1_error_pct": None if rel is None else 100.0 * rel,
            "k1": {"estimated": k1e, "true": k1t, "abs_error": abs(k1e - k1t), "rel_error": rel},
            "distortion": {"estimated": est.distortion.as_json(), "true": true.distortion.as_json()}}


def _truth_of(inp: PoseInput) -> dict[str, np.ndarray] | None:
    truth = {fr.name: fr.true_pose for fr in inp.frames if fr.true_pose is not None}
    return truth if len(truth) == len(inp.frames) else None


def score_against_truth(inp: PoseInput, registered: list[Frame], poses: np.ndarray, cfg: PoseConfig) -> dict | None:
    """:func:`score` of the recovered poses (output frame) against the truth (synth frame), when every
    view has a true pose; None otherwise."""
    truth = _truth_of(inp)
    if truth is None:
        return None
    radius, source = truth_scene_radius(np.stack(list(truth.values())), inp.meta or inp.truth_meta)
    est = {fr.name: p for fr, p in zip(registered, poses)}
    scored = score(est, truth, inp.names, radius, cfg, cfg.seed)
    scored["scene_radius_source"] = source
    return scored


def confidence_against_truth(inp: PoseInput, rec: Reconstruction, cfg: PoseConfig) -> dict | None:
    """How the truth-free check did: every mapper's registered views scored against the truth, with the
    check's verdict beside each view (the kept mapper: the final verdicts; the other: its epipolar
    trust), and the fraction of wrong views it caught and of right views it flagged."""
    truth = _truth_of(inp)
    if truth is None or rec.confidence is None:
        return None
    radius, _ = truth_scene_radius(np.stack(list(truth.values())), inp.meta or inp.truth_meta)
    verdict = {v["name"]: v["verdict"] for v in rec.confidence["views"]}
    out = {}
    for m, comp in rec.mains.items():
        est = {n: opengl_from_opencv(p) for n, p in comp.poses.items()}
        s = score(est, truth, inp.names, radius, cfg, cfg.seed)
        if not s.get("aligned"):
            out[m] = {"aligned": False}
            continue
        reg = [v for v in s["views"] if v["registered"]]
        entry = {"n_registered": len(reg), "n_correct": sum(v["correct"] for v in reg),
                 "rotation_error_deg": s["summary"]["rotation_error_deg"]}
        if m == rec.mapper:
            verdict_m = verdict
        else:  # the other mapper's views as the check judged them (epipolar agreement alone)
            untrusted = set(rec.confidence["mappers"].get(m, {}).get("untrusted", []))
            verdict_m = {v["name"]: "flagged" if v["name"] in untrusted else "trusted" for v in reg}
        wrong = [v["name"] for v in reg if not v["correct"]]
        right = [v["name"] for v in reg if v["correct"]]
        caught = [n for n in wrong if verdict_m.get(n) == "flagged"]
        lost = [n for n in right if verdict_m.get(n) == "flagged"]
        entry.update({"n_wrong": len(wrong), "n_wrong_flagged": len(caught), "n_right": len(right),
                      "n_right_flagged": len(lost), "caught_fraction": len(caught) / len(wrong) if wrong else None,
                      "right_flagged_fraction": len(lost) / len(right) if right else None,
                      "wrong_not_flagged": [n for n in wrong if n not in caught], "right_flagged": lost,
                      "views": [{"name": v["name"], "rotation_error_deg": v["rotation_error_deg"],
                                 "centre_error": v["centre_error"], "correct": v["correct"],
                                 "verdict": verdict_m.get(v["name"])} for v in reg]})
        out[m] = entry
    return {"kept_mapper": rec.mapper, "thresholds": {"rotation_deg": cfg.max_rotation_deg,
                                                     "centre_error_fraction": cfg.max_centre_error}, "mappers": out}


def output_meta(inp: PoseInput, cfg: PoseConfig, report: dict, result: SfmResult, norm: Normalised) -> dict:
    """meta.json: config, lineage, the box, timings, versions and the Sim(3) to the truth."""
    lo, hi = norm.aabb_lo, norm.aabb_hi
    truth = report.get("truth", {})
    c = report.get("confidence") or {}
    return {"stage": "pose", "complete": True, "config": asdict(cfg), "input": str(inp.data_dir.resolve()),
            "input_fingerprint": (inp.meta or inp.truth_meta).get("fingerprint"),
            "truth": str(inp.truth_dir.resolve()) if inp.truth_dir is not None else None,
            "aabb": [lo.tolist(), hi.tolist()], "scene_radius": float(np.linalg.norm(hi - lo) / 2),
            "view_dependent": inp.meta.get("view_dependent"),
            "view_dependent_materials": inp.meta.get("view_dependent_materials"),
            "unregistered": report["unregistered"], "timings": report["timings"],
            "mapper": report.get("mapper"), "camera_model": report.get("camera_model"),
            "undistort": report.get("undistort"), "rejected_blurry": report.get("rejected_blurry"),
            "confidence": {k: c.get(k) for k in ("verdict", "kept_mapper", "fallback", "decision", "n_trusted",
                                                 "n_flagged", "flagged", "distrusted")} if c else {"enabled": False},
            "versions": {**package_versions(), "pycolmap": pycolmap_version()},
            "has_cuda": result.has_cuda,
            "sim3_true_from_recon": truth.get("sim3_true_from_recon"),
            "sim3_recon_from_true": truth.get("sim3_recon_from_true"),
            "colmap_model": "colmap/sparse/0 (COLMAP frame; apply applied_transform and applied_scale)"}


def run_pose(data_dir: str | Path, out_dir: str | Path, cfg: PoseConfig = PoseConfig(),
             truth_dir: str | Path | None = None) -> dict:
    """Run SfM on ``data_dir`` and write the recovered dataset to ``out_dir`` (atomically, holding its lock);
    ``truth_dir``: a dataset with the true cameras of the same views (by file stem), to score against."""
    t_start = time.perf_counter()
    out_dir = refuse_non_directory(out_dir)
    with directory_lock(out_dir, "pose dataset"):
        return _pose_locked(Path(data_dir), out_dir, cfg, t_start, truth_dir)


def output_camera(inp: PoseInput, main: Component) -> Pinhole:
    """The camera of the dataset: the known one, else the reconstruction's (refused if its lens folds)."""
    cam = inp.intrinsics or pinhole_from_colmap_camera(main.camera)
    try:
        check_invertible(cam, cam.distortion, "the recovered camera")
    except CameraError as e:
        raise PoseError(f"{inp.data_dir}: {e}; a pinhole or simple_radial camera model avoids it") from e
    return cam


def delivered_views(inp: PoseInput, rec: Reconstruction, cfg: PoseConfig) -> tuple[list[Frame], set[str]]:
    """The registered views the dataset gets, and the names among them marked untrusted (``flag``).

    Raises:
        PoseError: with ``drop``, fewer than ``min_registered`` of the views remain trusted.
    """
    registered = [fr for fr in inp.frames if fr.name in rec.main.poses]
    flagged = set(rec.confidence["flagged"]) if rec.confidence else set()
    if cfg.distrusted == "flag" or not flagged:
        return registered, flagged
    kept = [fr for fr in registered if fr.name not in flagged]
    n = len(inp.frames)
    if len(kept) < cfg.min_registered * n:
        names = sorted(flagged)
        rows = [r for r in rec.confidence["views"] if r["verdict"] == "flagged"]
        elsewhere = sum("mapper places it" in r["reason"] for r in rows)
        raise PoseError(f"{inp.data_dir}: only {len(kept)} of {n} views keep a trusted pose ({len(kept) / n:.0%} < "
                        f"{cfg.min_registered:.0%}): {len(rows) - elsewhere} have matches that do not fit their pose "
                        f"and {elsewhere} are placed elsewhere by the other mapper while the matches support both "
                        f"({rec.confidence['decision']}); distrusted: "
                        f"{names[:10]}{' ...' if len(names) > 10 else ''}; {HELP}, or keep them marked (distrusted='flag')")
    return kept, set()


def _pose_locked(data_dir: Path, out_dir: Path, cfg: PoseConfig, t_start: float, truth_dir=None) -> dict:
    """:func:`run_pose` once the lock of ``out_dir`` is held."""
    inp = prepare_input(data_dir, cfg, truth_dir)
    with atomic_directory(out_dir) as tmp:
        rec = reconstruct(inp, cfg, tmp / "colmap")
        main = rec.main
        registered = [fr for fr in inp.frames if fr.name in main.poses]
        delivered, untrusted = delivered_views(inp, rec, cfg)
        norm = normalise(main, delivered, cfg, inp.data_dir)
        cam = output_camera(inp, main)
        write_dataset(tmp, inp, delivered, norm, cam, cfg.undistort, untrusted)
        report = sfm_report(inp, cfg, rec.result, main, registered)
        report.update({"mapper": rec.mapper, "n_delivered": len(delivered),
                       "dropped_distrusted": sorted({fr.name for fr in registered} - {fr.name for fr in delivered}),
                       "camera_model": rec.camera_choice,
                       "undistort": {"mode": cfg.undistort, "applied": not cam.distortion.is_identity,
                                     "distortion": cam.distortion.as_json()},
                       "blur": inp.blur, "rejected_blurry": inp.rejected,
                       "confidence": rec.confidence or {"enabled": False}})
        truth = score_against_truth(inp, delivered, norm.poses, cfg)
        if truth is not None:
            true_cam = truth_camera(inp)
            if true_cam is not None:
                truth["intrinsics"] = intrinsics_errors(cam, true_cam)
            check = confidence_against_truth(inp, rec, cfg)
            if check is not None:
                truth["confidence_check"] = check
            report["truth"] = truth
        report["timings"]["total_s"] = time.perf_counter() - t_start
        write_json_atomic(tmp / "pose_report.json", report)
        write_json_atomic(tmp / "meta.json", output_meta(inp, cfg, report, rec.result, norm))
    return report


def report_table(report: dict) -> str:
    """A short terminal table of the report."""
    lines = [f"registered {report['n_registered']}/{report['n_views']} views, {report['n_points3D']} points, "
             f"reprojection error {report['mean_reprojection_error_px']:.3f} px",
             "timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings"].items())]
    cm = report.get("camera_model")
    if cm:
        lines.append(f"camera: {cm.get('model')} ({cm.get('reason')})")
    if report.get("rejected_blurry"):
        lines.append(f"blurry, not posed: {[r['name'] for r in report['rejected_blurry']]}")
    c = report.get("confidence") or {}
    if c.get("enabled"):
        lines.append(f"confidence: {c['verdict']} ({c['n_trusted']} trusted, {c['n_flagged']} flagged, "
                     f"{'dropped' if c['distrusted'] == 'drop' else 'kept, marked'}): {c['decision']}")
        if c["flagged"]:
            lines.append(f"distrusted views: {c['flagged'][:12]}{' ...' if len(c['flagged']) > 12 else ''}")
    t = report.get("truth")
    if t and t.get("aligned"):
        s = t["summary"]
        r, c = s["rotation_error_deg"], s["centre_error"]
        lines.append(f"vs truth: {s['n_correct']}/{s['n_views']} correct (rotation < {t['thresholds']['rotation_deg']} deg, "
                     f"centre < {t['thresholds']['centre_error_fraction']:.0%} of radius {t['scene_radius']:.3g})")
        lines.append(f"{'':14s}{'mean':>10s}{'median':>10s}{'max':>10s}")
        lines.append(f"{'rotation deg':14s}{r['mean']:10.3f}{r['median']:10.3f}{r['max']:10.3f}")
        lines.append(f"{'centre / rad':14s}{c['mean']:10.4f}{c['median']:10.4f}{c['max']:10.4f}")
        bad = [v["name"] for v in t["views"] if not v["correct"]]
        if bad:
            lines.append(f"failed views: {bad[:12]}{' ...' if len(bad) > 12 else ''}")
        ti = t.get("intrinsics")
        if ti:
            lines.append(f"intrinsics vs truth: focal {ti['focal_error_pct_xy']['x']:+.2f} % / {ti['focal_error_pct_xy']['y']:+.2f} %, "
                         f"principal point {ti['principal_point_error_px']:.2f} px, k1 {ti['k1']['estimated']:.4f} "
                         f"(true {ti['k1']['true']:.4f})")
        cc = (t.get("confidence_check") or {}).get("mappers", {}).get(t.get("confidence_check", {}).get("kept_mapper"))
        if cc and "n_wrong" in cc:
            lines.append(f"check vs truth: flagged {cc['n_wrong_flagged']}/{cc['n_wrong']} wrong views and "
                         f"{cc['n_right_flagged']}/{cc['n_right']} right ones")
    return "\n".join(lines)
