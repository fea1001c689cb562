"""Truth-free pose confidence: does a reconstruction agree with the evidence it was built from?

A mapper can register every view with a sub-pixel reprojection error and still put half of them in
the wrong place: its error is measured on the tracks it kept, and a wrong view keeps few tracks. The
check here asks instead whether the *raw* evidence, the inlier matches of every verified image pair
in the database (matches the mapper may have thrown away), agrees with the recovered poses.

Notation. A view ``i`` has ``cam_i_from_world = [R_i | t_i]`` (OpenCV axes). For a pair ``(1, 2)``,
``cam2_from_cam1 = [R | t]`` with ``R = R_2 R_1^T``, ``t = t_2 - R t_1``, and the essential matrix
is ``E = [t/|t|]_x R``. A match ``x_1 <-> x_2`` (homogeneous points on the normalised image plane,
lens distortion undone by the reconstruction's own camera) has the Sampson distance (Hartley &
Zisserman eq. 11.9, on the normalised plane)::

    d = (x_2^T E x_1) / sqrt((E x_1)_1^2 + (E x_1)_2^2 + (E^T x_2)_1^2 + (E^T x_2)_2^2)

and ``d * f`` (``f`` the mean focal length) is its size in pixels. A match is *consistent* when
``d f < epipolar_px``. The per-view **epipolar agreement** is the fraction of consistent matches
over all verified pairs of the view whose other view is registered too: nearly all for a right
pose, few for a wrong one (docs/results/pipeline-modules.md#pose-confidence-check).

A view is *trusted* when its agreement is at least ``min_view_agreement``; a reconstruction
*passes* when at least ``min_trusted_fraction`` of its views are trusted (:func:`assess`). Two
reconstructions of one database (the two mappers) are ranked by :func:`better` and compared view by
view by :func:`mapper_agreement`; a view both trust but place differently is flagged
(:func:`verdicts`): the evidence cannot say which of the two is right.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.core.sim3 import pose_errors, ransac_sim3


@dataclass(frozen=True)
class ConfidenceConfig:
    epipolar_px: float = (
        2.0  # a match is consistent with the poses when its Sampson distance is below this (pixels)
    )
    min_view_agreement: float = (
        0.6  # a view is trusted when at least this fraction of its matches is consistent
    )
    min_trusted_fraction: float = (
        0.9  # a reconstruction passes when at least this fraction of its views is trusted
    )
    max_mapper_rotation_deg: float = 2.0  # two mappers agree on a view within this rotation ...
    max_mapper_centre: float = 0.05  # ... and this centre distance (fraction of the camera spread)
    strong_pair_matches: int = 30  # a pair with at least this many verified matches is strong ...
    broken_pair_agreement: float = 0.5  # ... and broken when fewer than this fraction fit the poses


def skew(v: np.ndarray) -> np.ndarray:
    """``[3, 3]`` cross-product matrix ``[v]_x`` of ``v`` ``[3]``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_from_poses(world_from_cam1: np.ndarray, world_from_cam2: np.ndarray) -> np.ndarray:
    """``[3, 3]`` essential matrix ``E = [t/|t|]_x R`` of ``cam2_from_cam1 = [R | t]`` (OpenCV
    axes).

    ``x_2^T E x_1 = 0`` for normalised points ``x_1, x_2`` of one scene point in views 1 and 2.
    """
    cam2_from_cam1 = np.linalg.inv(world_from_cam2) @ world_from_cam1
    r, t = cam2_from_cam1[:3, :3], cam2_from_cam1[:3, 3]
    return skew(t / max(float(np.linalg.norm(t)), 1e-12)) @ r


def sampson_distance(xy1: np.ndarray, xy2: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``[n]`` Sampson distances (normalised-plane units) of matches ``xy1, xy2`` ``[n, 2]`` under
    ``E``; infinite where a point is not finite (a camera model that cannot undistort it)."""
    h1 = np.concatenate([xy1, np.ones_like(xy1[:, :1])], 1)  # [n, 3]
    h2 = np.concatenate([xy2, np.ones_like(xy2[:, :1])], 1)
    ex1 = h1 @ e.T  # [n, 3] E x1
    etx2 = h2 @ e  # [n, 3] E^T x2
    num = np.abs(np.sum(h2 * ex1, 1))
    den = np.sqrt(ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + etx2[:, 0] ** 2 + etx2[:, 1] ** 2)
    d = num / np.maximum(den, 1e-15)
    return np.where(np.isfinite(d), d, np.inf)


class PairFit(NamedTuple):
    """How well one verified pair's matches fit the recovered poses."""

    name1: str
    name2: str
    n_matches: int
    n_consistent: int

    @property
    def agreement(self) -> float:
        return self.n_consistent / self.n_matches if self.n_matches else 0.0


def pair_fits(
    poses: dict[str, np.ndarray], pairs, focal_px: float, epipolar_px: float
) -> list[PairFit]:
    """The fit of every verified pair (:class:`~pipeline.pose.colmap.PairMatches`) whose two views
    both have a pose in ``poses`` (``[4, 4]`` OpenCV world_from_cam)."""
    out = []
    for p in pairs:
        if p.name1 not in poses or p.name2 not in poses:
            continue
        e = essential_from_poses(poses[p.name1], poses[p.name2])
        d = sampson_distance(p.xy1, p.xy2, e) * focal_px
        out.append(PairFit(p.name1, p.name2, len(d), int(np.sum(d < epipolar_px))))
    return out


def epipolar_agreement(
    poses: dict[str, np.ndarray], pairs, focal_px: float, epipolar_px: float
) -> dict[str, dict]:
    """Per registered view: ``{"n_pairs", "n_matches", "n_consistent", "agreement"}`` over the
    verified pairs whose two views both have a pose in ``poses`` (:func:`pair_fits`). A view with
    no such pair has agreement 0: nothing vouches for it."""
    return agreement_of_views(poses, pair_fits(poses, pairs, focal_px, epipolar_px))


def agreement_of_views(poses: dict[str, np.ndarray], fits: list[PairFit]) -> dict[str, dict]:
    """:func:`epipolar_agreement` from the pairs' fits."""
    acc = {n: [0, 0, 0] for n in poses}
    for f in fits:
        for n in (f.name1, f.name2):
            acc[n][0] += 1
            acc[n][1] += f.n_matches
            acc[n][2] += f.n_consistent
    return {
        n: {
            "n_pairs": a[0],
            "n_matches": a[1],
            "n_consistent": a[2],
            "agreement": a[2] / a[1] if a[1] else 0.0,
        }
        for n, a in acc.items()
    }


def folded_groups(names, fits: list[PairFit], cfg: ConfidenceConfig) -> dict[str, str]:
    """Views placed as a group apart from the rest: name -> reason.

    A rigid world makes every strong pair (``strong_pair_matches`` or more verified matches) fit the
    poses. The views fall into groups joined by strong pairs that fit; a group other than the
    largest that is tied to the largest only by strong pairs that are *broken* (fewer than
    ``broken_pair_agreement`` of their matches fit) sits where its strongest evidence says it does
    not: the group moved as a whole (a fold), so every view of it is named, including its interior
    ones, whose own agreement is high. Groups tied to the rest by no strong pair are left to the
    per-view check: no evidence contradicts them."""
    parent = {n: n for n in names}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    strong = [f for f in fits if f.n_matches >= cfg.strong_pair_matches]
    broken = [f for f in strong if f.agreement < cfg.broken_pair_agreement]
    for f in strong:
        if f.agreement >= cfg.broken_pair_agreement:
            parent[root(f.name1)] = root(f.name2)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(root(n), []).append(n)
    if len(groups) < 2:
        return {}
    main = max(groups, key=lambda g: (len(groups[g]), min(groups[g])))
    out = {}
    for g, members in groups.items():
        if g == main:
            continue
        against = [f for f in broken if {root(f.name1), root(f.name2)} == {g, main}]
        if not against:
            continue
        worst = max(f.agreement for f in against)
        for n in members:
            out[n] = (
                f"one of {len(members)} views placed as a group apart from the other "
                f"{len(groups[main])}: the {len(against)} strong pairs that join the two groups "
                f"fit the poses at most {worst:.0%} (a fold)"
            )
    return out


def mapper_agreement(
    poses_a: dict[str, np.ndarray], poses_b: dict[str, np.ndarray], seed: int = 0
) -> dict[str, dict]:
    """Per view registered by both: ``{"rotation_diff_deg", "centre_diff"}`` of reconstruction ``b``
    mapped onto ``a`` by a RANSAC Sim(3) of the camera centres; ``centre_diff`` is a fraction of
    ``a``'s camera spread (the median distance of its centres from their mean). Empty with fewer
    than 3 shared views."""
    names = [n for n in poses_a if n in poses_b]
    if len(names) < 3:
        return {}
    ca = np.stack([poses_a[n][:3, 3] for n in names])
    cb = np.stack([poses_b[n][:3, 3] for n in names])
    spread = max(float(np.median(np.linalg.norm(ca - ca.mean(0), axis=1))), 1e-12)
    sim, _ = ransac_sim3(cb, ca, threshold=0.1 * spread, seed=seed)
    rot, dist = pose_errors(
        sim.apply_pose(np.stack([poses_b[n] for n in names])), np.stack([poses_a[n] for n in names])
    )
    return {
        n: {"rotation_diff_deg": float(r), "centre_diff": float(d / spread)}
        for n, r, d in zip(names, rot, dist)
    }


@dataclass(frozen=True)
class Assessment:
    """The check of one reconstruction on its own."""

    mapper: str
    views: dict[
        str, dict
    ]  # name -> epipolar agreement (see :func:`epipolar_agreement`) and "trusted"
    n_views: int  # views given to COLMAP
    passed: bool

    @property
    def n_trusted(self) -> int:
        return sum(v["trusted"] for v in self.views.values())

    @property
    def median_agreement(self) -> float:
        return (
            float(np.median([v["agreement"] for v in self.views.values()])) if self.views else 0.0
        )

    def summary(self) -> dict:
        return {
            "mapper": self.mapper,
            "n_registered": len(self.views),
            "n_trusted": self.n_trusted,
            "trusted_fraction": self.n_trusted / max(self.n_views, 1),
            "median_epipolar_agreement": self.median_agreement,
            "passed": self.passed,
            "untrusted": [n for n, v in self.views.items() if not v["trusted"]],
        }


def assess(
    mapper: str,
    poses: dict[str, np.ndarray],
    pairs,
    focal_px: float,
    n_views: int,
    cfg: ConfidenceConfig,
) -> Assessment:
    """Epipolar agreement of every registered view, its trust, and whether the reconstruction passes
    (trusted views at least ``min_trusted_fraction`` of the ``n_views`` given to COLMAP)."""
    fits = pair_fits(poses, pairs, focal_px, cfg.epipolar_px)
    views = agreement_of_views(poses, fits)
    folds = folded_groups(list(poses), fits, cfg)
    for n, v in views.items():
        v["trusted"] = bool(v["agreement"] >= cfg.min_view_agreement and n not in folds)
        if n in folds:
            v["fold"] = folds[n]
    n_trusted = sum(v["trusted"] for v in views.values())
    return Assessment(mapper, views, n_views, bool(n_trusted >= cfg.min_trusted_fraction * n_views))


def better(a: Assessment, b: Assessment) -> Assessment:
    """The more trustworthy of two reconstructions of one database: more trusted views, then the
    higher median agreement; ``a`` on a tie."""
    return b if (b.n_trusted, b.median_agreement) > (a.n_trusted, a.median_agreement) else a


def verdicts(
    kept: Assessment, other: Assessment | None, agreement: dict[str, dict], cfg: ConfidenceConfig
) -> dict[str, dict]:
    """Per view of ``kept``: ``{"verdict": "trusted" | "flagged", "reason": ...}``.

    Flagged: the view's epipolar agreement is below ``min_view_agreement``, or ``other`` passed too,
    trusts the view as well, and places it elsewhere (beyond the mapper-agreement thresholds) while
    the two agree on most of the views they share. When they disagree on most of them, one of the
    two reconstructions differs as a whole (a fold), which singles out no view of ``kept``: its
    own check decides, and the reason says so.
    """
    out = {}
    apart = _placed_apart(kept, other, agreement, cfg)
    local = len(apart) <= 0.5 * max(1, len(agreement))
    for n, v in kept.views.items():
        if "fold" in v and v["agreement"] >= cfg.min_view_agreement:
            out[n] = {"verdict": "flagged", "reason": v["fold"]}
            continue
        if not v["trusted"]:
            out[n] = {
                "verdict": "flagged",
                "reason": f"only {v['agreement']:.0%} of its {v['n_matches']} verified matches "
                f"({v['n_pairs']} pairs) fit the recovered poses (need "
                f"{cfg.min_view_agreement:.0%})",
            }
            continue
        a = agreement.get(n)
        if n in apart and local:
            out[n] = {
                "verdict": "flagged",
                "reason": f"the {other.mapper} mapper places it {a['rotation_diff_deg']:.1f} deg "
                f"and {a['centre_diff']:.1%} of the camera spread away, and the matches support "
                "both",
            }
        else:
            whole = (
                f"; the {other.mapper} mapper places {len(apart)} of {len(agreement)} shared views "
                "elsewhere: its reconstruction differs as a whole, which singles out no view"
                if apart and not local
                else ""
            )
            out[n] = {
                "verdict": "trusted",
                "reason": f"{v['agreement']:.0%} of {v['n_matches']} verified matches fit{whole}",
            }
    return out


def _placed_apart(
    kept: Assessment, other: Assessment | None, agreement: dict[str, dict], cfg: ConfidenceConfig
) -> set[str]:
    """The views that ``other`` (when it passed) trusts too and places beyond the mapper-agreement
    thresholds."""
    if other is None or not other.passed:
        return set()
    return {
        n
        for n, a in agreement.items()
        if kept.views.get(n, {}).get("trusted")
        and other.views.get(n, {}).get("trusted")
        and (
            a["rotation_diff_deg"] > cfg.max_mapper_rotation_deg
            or a["centre_diff"] > cfg.max_mapper_centre
        )
    }
