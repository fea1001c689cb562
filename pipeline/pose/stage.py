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
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.core.conventions import Pinhole, opengl_from_opencv
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_directory, package_versions, write_json_atomic
from pipeline.core.sim3 import pose_errors, ransac_sim3, rotation_to_align

from .colmap import SfmOptions, pycolmap_version, run_sfm

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class PoseError(NerflabError, RuntimeError):
    """The pose stage cannot produce a trustworthy dataset; the message says why and what helps."""


HELP = ("what usually helps: more texture on the object, more views (or higher resolution), "
        "exhaustive matching, or the other mapper (--mapper global|incremental)")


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


def _check_image(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            return im.size
    except Exception as e:
        raise PoseError(f"{path}: unreadable image ({e})") from e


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
        for f in t.get("frames", []):
            img = data_dir / f["file_path"]
            sfm = data_dir / f.get("white_file_path", f["file_path"])
            pose = np.asarray(f["transform_matrix"], np.float64) if "transform_matrix" in f else None
            mask = data_dir / f["mask_path"] if f.get("mask_path") else None
            frames.append(Frame(sfm.name, sfm, f["file_path"], img, mask, pose, split_of.get(f["file_path"], f.get("split", "train"))))
        sfm_dirs = {fr.sfm_path.parent for fr in frames}
        if len(sfm_dirs) > 1:
            raise PoseError(f"{tj}: images live in several folders {sorted(map(str, sfm_dirs))}; COLMAP needs one")
        return frames, t, meta
    folder = data_dir / "images" if (data_dir / "images").is_dir() else data_dir
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    frames = [Frame(p.name, p, f"images/{p.name}", p, None, None, "train") for p in paths]
    n = len(frames)
    for i, fr in enumerate(frames):  # LLFF-style hold-out when nothing says otherwise
        fr.split = "test" if i % 8 == 0 and n >= 8 else ("val" if i % 8 == 1 and n >= 8 else "train")
    return frames, None, meta


def focus_point(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """Least-squares point nearest to all optical axes (the point the cameras look at)."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for m in world_from_cam_gl:
        d = -m[:3, 2]
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ m[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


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


def run_pose(data_dir: str | Path, out_dir: str | Path, cfg: PoseConfig = PoseConfig()) -> dict:
    """Run SfM on ``data_dir`` and write the recovered dataset to ``out_dir`` (atomically)."""
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    t_start = time.perf_counter()
    frames, transforms, in_meta = discover(data_dir)
    if not frames:
        raise PoseError(f"{data_dir}: no images (PNG or JPG) found")
    if len(frames) < 2:
        raise PoseError(f"{data_dir}: a single image cannot be posed; SfM needs at least 2 views "
                        "(in practice 20 or more around an object)")
    sizes = {}
    for fr in frames:
        sizes[fr.name] = _check_image(fr.sfm_path)
    intr = None
    if cfg.intrinsics == "known":
        if transforms is None or "fl_x" not in transforms and "camera_angle_x" not in transforms:
            raise PoseError(f"{data_dir}: --intrinsics known needs a transforms.json with fl_x/fl_y/cx/cy; "
                            "use --intrinsics estimate")
        distinct = set(sizes.values())
        if len(distinct) > 1:
            raise PoseError(f"{data_dir}: images have different sizes {sorted(distinct)}; known intrinsics need one size")
        w, h = next(iter(distinct))
        t = transforms
        fl_x = float(t.get("fl_x", 0.5 * w / np.tan(0.5 * float(t.get("camera_angle_x", 1.0)))))
        intr = Pinhole(fl_x, float(t.get("fl_y", fl_x)), float(t.get("cx", w / 2)), float(t.get("cy", h / 2)), w, h)
        if (int(t.get("w", w)), int(t.get("h", h))) != (w, h):
            raise PoseError(f"{data_dir}: transforms.json says {t.get('w')}x{t.get('h')} but the images are {w}x{h}")
    names = [fr.name for fr in frames]
    if len(set(names)) != len(names):
        raise PoseError(f"{data_dir}: image file names are not unique")
    sfm_dir = frames[0].sfm_path.parent
    opts = SfmOptions(mapper=cfg.mapper, matcher=cfg.matcher, intrinsics=intr, seed=cfg.seed)
    with atomic_directory(out_dir) as tmp:
        result = run_sfm(sfm_dir, names, tmp / "colmap", opts)
        comps = [c for c in result.components if c.poses]
        if not comps:
            raise PoseError(f"{data_dir}: COLMAP registered no views ({cfg.mapper} mapper, {result.n_verified_pairs} "
                            f"verified image pairs); {HELP}")
        main = comps[0]
        others = [len(c.poses) for c in comps[1:] if len(c.poses) >= 3]
        if others:
            raise PoseError(f"{data_dir}: the reconstruction split into {1 + len(others)} components "
                            f"(sizes {[len(main.poses)] + others}); {HELP}")
        unregistered = [n for n in names if n not in main.poses]
        rate = len(main.poses) / len(names)
        if rate < cfg.min_registered:
            raise PoseError(f"{data_dir}: only {len(main.poses)} of {len(names)} views registered "
                            f"({rate:.0%} < {cfg.min_registered:.0%}); unregistered: {unregistered[:10]}"
                            f"{' ...' if len(unregistered) > 10 else ''}; {HELP}")
        reg = [fr for fr in frames if fr.name in main.poses]
        gl = np.stack([opengl_from_opencv(main.poses[fr.name]) for fr in reg])
        transform, scale = normalisation(gl)
        poses_out = apply_normalisation(gl, transform, scale)
        pts = main.points[(main.track_lengths >= 2)] if len(main.points) else main.points
        pts_out = scale * (pts @ transform[:, :3].T + transform[:, 3])
        if len(pts_out) < 10:
            raise PoseError(f"{data_dir}: only {len(pts_out)} sparse points; cannot bound the scene; {HELP}")
        lo, hi = robust_aabb(pts_out, cfg.aabb_percentile, cfg.aabb_margin)
        if intr is None:
            cam = main.camera
            p = cam["params"]
            fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if len(p) == 3 else (p[0], p[1], p[2], p[3])
            out_cam = Pinhole(fx, fy, cx, cy, cam["width"], cam["height"])
        else:
            out_cam = intr
        # Copy images (and masks) so the dataset stands on its own.
        out_frames = []
        for fr, pose in zip(reg, poses_out):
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
        split_lists = {s: [f["file_path"] for f in out_frames if f["split"] == s] for s in ("train", "val", "test")}
        if not split_lists["train"]:
            raise PoseError(f"{data_dir}: no training view registered; {HELP}")
        out_t = {
            "camera_model": "PINHOLE", "fl_x": out_cam.fl_x, "fl_y": out_cam.fl_y, "cx": out_cam.cx, "cy": out_cam.cy,
            "w": out_cam.w, "h": out_cam.h, "camera_angle_x": out_cam.camera_angle_x,
            "aabb": [lo.tolist(), hi.tolist()],
            "applied_transform": transform.tolist(), "applied_scale": scale,
            "background": (transforms or {}).get("background", "transparent" if frames[0].src_image.suffix == ".png" else "visible"),
            "frames": out_frames,
            **{f"{s}_filenames": v for s, v in split_lists.items()},
        }
        write_json_atomic(tmp / "transforms.json", out_t)
        report = {"stage": "pose", "data_dir": str(data_dir.resolve()), "config": asdict(cfg),
                  "n_views": len(names), "n_registered": len(reg), "registration_rate": rate,
                  "unregistered": unregistered, "n_points3D": int(len(main.points)),
                  "mean_reprojection_error_px": main.mean_reprojection_error,
                  "mean_track_length": float(main.track_lengths.mean()) if len(main.track_lengths) else 0.0,
                  "n_verified_pairs": result.n_verified_pairs,
                  "keypoints_per_image_median": float(np.median(list(result.n_keypoints.values()))) if result.n_keypoints else None,
                  "camera": main.camera, "timings": result.timings}
        truth = {fr.name: fr.true_pose for fr in frames if fr.true_pose is not None}
        if len(truth) == len(frames):
            # Scoring compares the recovered poses (output frame) with the truth (synth frame).
            radius = float(in_meta.get("scene_radius") or np.median(np.linalg.norm(
                np.stack(list(truth.values()))[:, :3, 3] - focus_point(np.stack(list(truth.values()))), axis=1)))
            est = {fr.name: p for fr, p in zip(reg, poses_out)}
            report["truth"] = score(est, truth, names, radius, cfg, cfg.seed)
            report["truth"]["scene_radius_source"] = "synth meta.json scene_radius" if in_meta.get("scene_radius") else \
                "median camera distance to the focus point"
        report["timings"]["total_s"] = time.perf_counter() - t_start
        write_json_atomic(tmp / "pose_report.json", report)
        meta = {"stage": "pose", "complete": True, "config": asdict(cfg), "input": str(data_dir.resolve()),
                "input_fingerprint": (in_meta.get("fingerprint") if in_meta else None),
                "aabb": [lo.tolist(), hi.tolist()], "scene_radius": float(np.linalg.norm(hi - lo) / 2),
                "view_dependent": in_meta.get("view_dependent"),
                "view_dependent_materials": in_meta.get("view_dependent_materials"),
                "unregistered": unregistered, "timings": report["timings"],
                "versions": {**package_versions(), "pycolmap": pycolmap_version()},
                "has_cuda": result.has_cuda,
                "sim3_true_from_recon": report.get("truth", {}).get("sim3_true_from_recon"),
                "sim3_recon_from_true": report.get("truth", {}).get("sim3_recon_from_true"),
                "colmap_model": "colmap/sparse/0 (COLMAP frame; apply applied_transform and applied_scale)"}
        write_json_atomic(tmp / "meta.json", meta)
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
