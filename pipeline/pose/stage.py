"""The pose stage: recover cameras with COLMAP and, where the truth is known, say how wrong they are.

Input: a synth dataset (``transforms.json`` with true poses: used for scoring only, and for the
intrinsics with ``intrinsics="known"``) or any folder of PNG/JPG images.

Output (``OUT``), a dataset the nerf stage reads unchanged::

    transforms.json   recovered OpenGL camera-to-world poses of the registered views, intrinsics,
                      split lists (registered views only), aabb from the sparse points,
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
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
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
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    package_versions,
    refuse_non_directory,
    write_json_atomic,
)
from pipeline.core.imageio import ImageError, read_image
from pipeline.core.sim3 import pose_errors, ransac_sim3, rotation_to_align

from .colmap import Component, SfmOptions, SfmResult, pycolmap_version, run_sfm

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
    mapper: Literal["global", "incremental"] = "global"
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    intrinsics: Literal["known", "estimate"] = "known"  # known: fixed PINHOLE from transforms.json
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
    intrinsics: Pinhole | None  # known PINHOLE intrinsics to keep fixed, or None to estimate them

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


def prepare_input(data_dir: Path, cfg: PoseConfig) -> PoseInput:
    """Discover the views of ``data_dir`` and check everything SfM needs before it runs."""
    frames, transforms, meta = discover(data_dir)
    check_view_count(data_dir, frames)
    sizes, first, n_same = {}, None, 0  # n_same: views that are the same picture as the first
    for fr in frames:
        img = _check_image(fr.sfm_path)
        sizes[fr.name] = (img.shape[1], img.shape[0])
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
    return PoseInput(data_dir, frames, transforms, meta, intr)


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
    lo, hi = robust_aabb(pts_out, cfg.aabb_percentile, cfg.aabb_margin)
    return Normalised(poses_out, transform, scale, lo, hi)


def pinhole_from_colmap_camera(camera: dict) -> Pinhole:
    """A COLMAP PINHOLE (fx, fy, cx, cy) or SIMPLE_PINHOLE (f, cx, cy) camera as a :class:`Pinhole`."""
    p = camera["params"]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if len(p) == 3 else (p[0], p[1], p[2], p[3])
    return Pinhole(fx, fy, cx, cy, camera["width"], camera["height"])


def split_lists(out_frames: list[dict]) -> dict[str, list[str]]:
    """``{"train": [file_path, ...], "val": [...], "test": [...]}`` of the output frames."""
    return {s: [f["file_path"] for f in out_frames if f["split"] == s] for s in ("train", "val", "test")}


def copy_views(tmp: Path, registered: list[Frame], poses: np.ndarray) -> list[dict]:
    """Copy the registered images (and masks) into ``tmp``; their transforms.json frames."""
    out_frames = []
    for fr, pose in zip(registered, poses):
        dst = tmp / fr.image_rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(fr.src_image, dst)
        entry = {"file_path": fr.image_rel, "transform_matrix": pose.tolist(), "colmap_name": fr.name,
                 "split": fr.split}
        if fr.mask_src is not None and fr.mask_src.is_file():
            rel = f"masks/{fr.mask_src.name}"
            (tmp / "masks").mkdir(exist_ok=True)
            shutil.copy2(fr.mask_src, tmp / rel)
            entry["mask_path"] = rel
        out_frames.append(entry)
    return out_frames


def output_transforms(inp: PoseInput, cam: Pinhole, norm: Normalised, out_frames: list[dict]) -> dict:
    """The output transforms.json (the layout is documented in the module docstring)."""
    png = inp.frames[0].src_image.suffix == ".png"
    return {
        "camera_model": "PINHOLE", "fl_x": cam.fl_x, "fl_y": cam.fl_y, "cx": cam.cx, "cy": cam.cy,
        "w": cam.w, "h": cam.h, "camera_angle_x": cam.camera_angle_x,
        "aabb": [norm.aabb_lo.tolist(), norm.aabb_hi.tolist()],
        "aabb_source": "sfm_points",  # a box around sparse points: the nerf stage prefers silhouettes
        "applied_transform": norm.transform.tolist(), "applied_scale": norm.scale,
        "background": (inp.transforms or {}).get("background", "transparent" if png else "visible"),
        "frames": out_frames,
        **{f"{s}_filenames": v for s, v in split_lists(out_frames).items()},
    }


def write_dataset(tmp: Path, inp: PoseInput, registered: list[Frame], norm: Normalised, cam: Pinhole) -> None:
    """The dataset the nerf stage reads: the registered images (and masks) and transforms.json."""
    out_frames = copy_views(tmp, registered, norm.poses)
    if not split_lists(out_frames)["train"]:
        raise PoseError(f"{inp.data_dir}: no training view registered; {HELP}")
    write_json_atomic(tmp / "transforms.json", output_transforms(inp, cam, norm, out_frames))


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


def score_against_truth(inp: PoseInput, registered: list[Frame], poses: np.ndarray, cfg: PoseConfig) -> dict | None:
    """:func:`score` of the recovered poses (output frame) against the truth (synth frame), when every
    view has a true pose; None otherwise."""
    truth = {fr.name: fr.true_pose for fr in inp.frames if fr.true_pose is not None}
    if len(truth) != len(inp.frames):
        return None
    radius, source = truth_scene_radius(np.stack(list(truth.values())), inp.meta)
    est = {fr.name: p for fr, p in zip(registered, poses)}
    scored = score(est, truth, inp.names, radius, cfg, cfg.seed)
    scored["scene_radius_source"] = source
    return scored


def output_meta(inp: PoseInput, cfg: PoseConfig, report: dict, result: SfmResult, norm: Normalised) -> dict:
    """meta.json: config, lineage, the box, timings, versions and the Sim(3) to the truth."""
    lo, hi = norm.aabb_lo, norm.aabb_hi
    truth = report.get("truth", {})
    return {"stage": "pose", "complete": True, "config": asdict(cfg), "input": str(inp.data_dir.resolve()),
            "input_fingerprint": (inp.meta.get("fingerprint") if inp.meta else None),
            "aabb": [lo.tolist(), hi.tolist()], "scene_radius": float(np.linalg.norm(hi - lo) / 2),
            "view_dependent": inp.meta.get("view_dependent"),
            "view_dependent_materials": inp.meta.get("view_dependent_materials"),
            "unregistered": report["unregistered"], "timings": report["timings"],
            "versions": {**package_versions(), "pycolmap": pycolmap_version()},
            "has_cuda": result.has_cuda,
            "sim3_true_from_recon": truth.get("sim3_true_from_recon"),
            "sim3_recon_from_true": truth.get("sim3_recon_from_true"),
            "colmap_model": "colmap/sparse/0 (COLMAP frame; apply applied_transform and applied_scale)"}


def run_pose(data_dir: str | Path, out_dir: str | Path, cfg: PoseConfig = PoseConfig()) -> dict:
    """Run SfM on ``data_dir`` and write the recovered dataset to ``out_dir`` (atomically, holding its lock)."""
    t_start = time.perf_counter()
    out_dir = refuse_non_directory(out_dir)
    with directory_lock(out_dir, "pose dataset"):
        return _pose_locked(Path(data_dir), out_dir, cfg, t_start)


def _pose_locked(data_dir: Path, out_dir: Path, cfg: PoseConfig, t_start: float) -> dict:
    """:func:`run_pose` once the lock of ``out_dir`` is held."""
    inp = prepare_input(data_dir, cfg)
    with atomic_directory(out_dir) as tmp:
        result = run_sfm(inp.sfm_dir, inp.names, tmp / "colmap", sfm_options(cfg, inp.intrinsics))
        main = main_component(result, inp, cfg)
        registered = [fr for fr in inp.frames if fr.name in main.poses]
        norm = normalise(main, registered, cfg, inp.data_dir)
        write_dataset(tmp, inp, registered, norm, inp.intrinsics or pinhole_from_colmap_camera(main.camera))
        report = sfm_report(inp, cfg, result, main, registered)
        truth = score_against_truth(inp, registered, norm.poses, cfg)
        if truth is not None:
            report["truth"] = truth
        report["timings"]["total_s"] = time.perf_counter() - t_start
        write_json_atomic(tmp / "pose_report.json", report)
        write_json_atomic(tmp / "meta.json", output_meta(inp, cfg, report, result, norm))
    return report


def report_table(report: dict) -> str:
    """A short terminal table of the report."""
    lines = [f"registered {report['n_registered']}/{report['n_views']} views, {report['n_points3D']} points, "
             f"reprojection error {report['mean_reprojection_error_px']:.3f} px",
             "timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings"].items())]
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
    return "\n".join(lines)
