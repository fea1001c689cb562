"""Similarity transforms (Sim(3)) and pose errors.

A similarity maps ``x -> s R x + t``. :func:`umeyama` is the closed-form least-squares fit
(Umeyama 1991); :func:`ransac_sim3` wraps it in RANSAC over point correspondences so that a few
grossly wrong cameras cannot drag the alignment. Applied to a camera-to-world pose
``[R_c | c]``, a similarity gives ``[R R_c | s R c + t]`` (the camera axes rotate, the centre
moves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sim3:
    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``[n, 3]`` points -> ``s R p + t``."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_pose(self, world_from_cam: np.ndarray) -> np.ndarray:
        """Map ``[..., 4, 4]`` camera-to-world poses (any camera axes) through the similarity."""
        m = np.array(world_from_cam, dtype=np.float64, copy=True)
        m[..., :3, :3] = self.rotation @ m[..., :3, :3]
        m[..., :3, 3] = self.apply(m[..., :3, 3].reshape(-1, 3)).reshape(m[..., :3, 3].shape)
        return m

    def inverse(self) -> "Sim3":
        r_inv = self.rotation.T
        return Sim3(1.0 / self.scale, r_inv, -(r_inv @ self.translation) / self.scale)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict:
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "matrix": self.matrix().tolist(),
            "maps": "x_to = scale * rotation @ x_from + translation",
        }

    @staticmethod
    def from_dict(d: dict) -> "Sim3":
        return Sim3(
            float(d["scale"]),
            np.asarray(d["rotation"], np.float64),
            np.asarray(d["translation"], np.float64),
        )


def umeyama(src: np.ndarray, dst: np.ndarray) -> Sim3:
    """Least-squares similarity with ``dst ~ s R src + t``. Needs >= 3 non-collinear points."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(
            f"umeyama needs two [n, 3] arrays of the same shape, got {src.shape} and {dst.shape}"
        )
    if len(src) < 3:
        raise ValueError(f"umeyama needs at least 3 correspondences, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    if var_s <= 0:
        raise ValueError("umeyama: the source points coincide")
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    r = u @ s_fix @ vt
    scale = float(np.trace(np.diag(d) @ s_fix) / var_s)
    t = mu_d - scale * r @ mu_s
    return Sim3(scale, r, t)


def ransac_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: float,
    iters: int = 500,
    seed: int = 0,
    min_inliers: int = 3,
) -> tuple[Sim3, np.ndarray]:
    """Robust Sim(3): RANSAC on minimal 3-point samples, refit on the inliers.

    Args:
        threshold: inlier distance in ``dst`` units.
    Returns:
        (similarity, inlier mask ``[n]``).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise ValueError(f"need at least 3 correspondences for Sim(3), got {n}")
    rng = np.random.default_rng(seed)
    best_mask, best_err = None, np.inf
    for _ in range(iters):
        idx = rng.choice(n, 3, replace=False)
        try:
            sim = umeyama(src[idx], dst[idx])
        except ValueError:
            continue
        if not np.isfinite(sim.scale) or sim.scale <= 0:
            continue
        err = np.linalg.norm(sim.apply(src) - dst, axis=1)
        mask = err < threshold
        score = mask.sum(), -err[mask].sum()
        if best_mask is None or score > (best_mask.sum(), -best_err):
            best_mask, best_err = mask, err[mask].sum()
    if best_mask is None or best_mask.sum() < min_inliers:
        sim = umeyama(src, dst)
        return sim, np.ones(n, bool)
    sim = umeyama(src[best_mask], dst[best_mask])
    for _ in range(3):  # re-estimate inliers with the refined fit
        mask = np.linalg.norm(sim.apply(src) - dst, axis=1) < threshold
        if mask.sum() < min_inliers:
            break
        sim = umeyama(src[mask], dst[mask])
        best_mask = mask
    return sim, best_mask


def refine_with_orientations(
    sim: Sim3, est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray, arm: float
) -> Sim3:
    """``sim`` refitted on the cameras' centres *and* orientations: each pose ``[n, 4, 4]`` stands
    for its centre and the three points ``arm`` (``true`` units) along its axes, and one Umeyama
    fit aligns all ``4 n`` points.

    Centres alone leave the rotation about a line of nearly collinear cameras (an arc, a walk)
    loosely fixed, which shows up as the same rotation error on every view; the axis points fix
    it. The scale of ``sim`` sizes the arm in ``est`` units."""
    arm_est = arm / sim.scale

    def points(poses: np.ndarray, a: float) -> np.ndarray:  # [4 n, 3]
        c = poses[:, :3, 3]
        axes = [c + a * poses[:, :3, k] for k in range(3)]
        return np.concatenate([c, *axes])

    return umeyama(points(est_world_from_cam, arm_est), points(true_world_from_cam, arm))


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (robust near 0 and 180)."""
    c = (np.trace(r) - 1.0) / 2.0
    s = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    return math.degrees(math.atan2(s, c))


def pose_errors(
    est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose rotation error (degrees) and centre distance; poses ``[n, 4, 4]`` in one frame."""
    rot = np.array(
        [
            rotation_angle_deg(t[:3, :3].T @ e[:3, :3])
            for e, t in zip(est_world_from_cam, true_world_from_cam)
        ]
    )
    dist = np.linalg.norm(est_world_from_cam[:, :3, 3] - true_world_from_cam[:, :3, 3], axis=1)
    return rot, dist


def rotation_to_align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: rotate pi about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)
