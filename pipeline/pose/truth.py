"""The pose stage against the truth where it exists: pose, intrinsics and confidence-check scores
(used to score only, never to pose; see :mod:`pipeline.pose.stage`)."""

from __future__ import annotations

import numpy as np

from pipeline.core.conventions import Pinhole, focus_point, intrinsics_from_json, opengl_from_opencv
from pipeline.core.distortion import CameraError
from pipeline.core.sim3 import pose_errors, ransac_sim3, refine_with_orientations
from pipeline.pose.colmap import Reconstruction
from pipeline.pose.config import PoseConfig
from pipeline.pose.inputs import Frame, PoseInput


def score(
    est: dict[str, np.ndarray],
    truth: dict[str, np.ndarray],
    all_names: list[str],
    scene_radius: float,
    cfg: PoseConfig,
    seed: int = 0,
) -> dict:
    """Align estimated to true cameras with a robust Sim(3) of the centres, refitted on the
    inliers' centres and orientations (:func:`~pipeline.core.sim3.refine_with_orientations`), and
    score every view."""
    names = [n for n in all_names if n in est]
    src = np.stack([est[n][:3, 3] for n in names])
    dst = np.stack([truth[n][:3, 3] for n in names])
    if len(names) < 3:
        return {"aligned": False, "reason": f"only {len(names)} registered views; need 3 to align"}
    sim, inliers = ransac_sim3(
        src, dst, threshold=2 * cfg.max_centre_error * scene_radius, seed=seed
    )
    est_poses, true_poses = np.stack([est[n] for n in names]), np.stack([truth[n] for n in names])
    if (
        inliers.sum() >= 3
    ):  # the gauge from the inliers' orientations too (a constant offset is none)
        sim = refine_with_orientations(
            sim, est_poses[inliers], true_poses[inliers], arm=scene_radius
        )
    aligned = sim.apply_pose(est_poses)
    rot, dist = pose_errors(aligned, true_poses)
    rel = dist / scene_radius
    views = []
    for i, n in enumerate(names):
        views.append(
            {
                "name": n,
                "registered": True,
                "rotation_error_deg": float(rot[i]),
                "centre_error": float(rel[i]),
                "correct": bool(rot[i] < cfg.max_rotation_deg and rel[i] < cfg.max_centre_error),
                "alignment_inlier": bool(inliers[i]),
            }
        )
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
        "thresholds": {
            "rotation_deg": cfg.max_rotation_deg,
            "centre_error_fraction": cfg.max_centre_error,
        },
        "views": views,
        "summary": {
            "n_views": n_all,
            "n_registered": len(names),
            "registration_rate": len(names) / n_all,
            "n_correct": correct,
            "correct_rate": correct / n_all,
            "rotation_error_deg": {
                "mean": float(rot.mean()),
                "median": float(np.median(rot)),
                "max": float(rot.max()),
            },
            "centre_error": {
                "mean": float(rel.mean()),
                "median": float(np.median(rel)),
                "max": float(rel.max()),
            },
        },
    }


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
        return intrinsics_from_json(
            t, None, int(t["w"]), int(t["h"]), "the truth's transforms.json"
        )
    except CameraError:
        return None


def intrinsics_errors(est: Pinhole, true: Pinhole) -> dict:
    """Focal errors in % of the true focal, principal point error in pixels, and the distortion's k1
    error (relative to the true k1 where it is not 0) of ``est`` against ``true``."""
    k1e, k1t = est.distortion.k1, true.distortion.k1
    fx, fy = 100.0 * (est.fl_x / true.fl_x - 1.0), 100.0 * (est.fl_y / true.fl_y - 1.0)
    rel = abs(k1e - k1t) / abs(k1t) if k1t else None
    return {
        "focal_error_pct": (fx + fy) / 2,
        "focal_error_pct_xy": {"x": fx, "y": fy},
        "principal_point_error_px": float(np.hypot(est.cx - true.cx, est.cy - true.cy)),
        "k1_error_pct": None if rel is None else 100.0 * rel,
        "k1": {"estimated": k1e, "true": k1t, "abs_error": abs(k1e - k1t), "rel_error": rel},
        "distortion": {"estimated": est.distortion.as_json(), "true": true.distortion.as_json()},
    }


def _truth_of(inp: PoseInput) -> dict[str, np.ndarray] | None:
    truth = {fr.name: fr.true_pose for fr in inp.frames if fr.true_pose is not None}
    return truth if len(truth) == len(inp.frames) else None


def score_against_truth(
    inp: PoseInput, registered: list[Frame], poses: np.ndarray, cfg: PoseConfig
) -> dict | None:
    """:func:`score` of the recovered poses (output frame) against the truth (synth frame), when
    every view has a true pose; None otherwise."""
    truth = _truth_of(inp)
    if truth is None:
        return None
    radius, source = truth_scene_radius(np.stack(list(truth.values())), inp.meta or inp.truth_meta)
    est = {fr.name: p for fr, p in zip(registered, poses)}
    scored = score(est, truth, inp.names, radius, cfg, cfg.seed)
    scored["scene_radius_source"] = source
    return scored


def confidence_against_truth(inp: PoseInput, rec: Reconstruction, cfg: PoseConfig) -> dict | None:
    """How the truth-free check did: every mapper's registered views scored against the truth, with
    the check's verdict beside each view (the kept mapper: the final verdicts; the other: its
    epipolar trust), and the fraction of wrong views it caught and of right views it flagged."""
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
        entry = {
            "n_registered": len(reg),
            "n_correct": sum(v["correct"] for v in reg),
            "rotation_error_deg": s["summary"]["rotation_error_deg"],
        }
        if m == rec.mapper:
            verdict_m = verdict
        else:  # the other mapper's views as the check judged them (epipolar agreement alone)
            untrusted = set(rec.confidence["mappers"].get(m, {}).get("untrusted", []))
            verdict_m = {v["name"]: "flagged" if v["name"] in untrusted else "trusted" for v in reg}
        wrong = [v["name"] for v in reg if not v["correct"]]
        right = [v["name"] for v in reg if v["correct"]]
        caught = [n for n in wrong if verdict_m.get(n) == "flagged"]
        lost = [n for n in right if verdict_m.get(n) == "flagged"]
        entry.update(
            {
                "n_wrong": len(wrong),
                "n_wrong_flagged": len(caught),
                "n_right": len(right),
                "n_right_flagged": len(lost),
                "caught_fraction": len(caught) / len(wrong) if wrong else None,
                "right_flagged_fraction": len(lost) / len(right) if right else None,
                "wrong_not_flagged": [n for n in wrong if n not in caught],
                "right_flagged": lost,
                "views": [
                    {
                        "name": v["name"],
                        "rotation_error_deg": v["rotation_error_deg"],
                        "centre_error": v["centre_error"],
                        "correct": v["correct"],
                        "verdict": verdict_m.get(v["name"]),
                    }
                    for v in reg
                ],
            }
        )
        out[m] = entry
    return {
        "kept_mapper": rec.mapper,
        "thresholds": {
            "rotation_deg": cfg.max_rotation_deg,
            "centre_error_fraction": cfg.max_centre_error,
        },
        "mappers": out,
    }
