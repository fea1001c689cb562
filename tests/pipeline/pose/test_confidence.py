"""The truth-free pose check (pipeline/pose/confidence.py)
on closed forms and planted wrong poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.core.sim3 import Sim3
from pipeline.eval.report import pose_confidence_table, stage_rows
from pipeline.pose import confidence as conf
from pipeline.pose.colmap import PairMatches
from tests.helpers import random_rotation

FOCAL = 300.0


def ring_of_cameras(n: int) -> dict[str, np.ndarray]:
    """``n`` OpenCV world_from_cam poses on a ring of radius 4 at height 1,
    looking at the origin."""
    poses = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 1.0])
        z = -c / np.linalg.norm(c)  # forward
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, y, z], 1)
        m[:3, 3] = c
        poses[f"v{i:02d}"] = m
    return poses


def project(world_from_cam: np.ndarray, pts: np.ndarray) -> np.ndarray:
    cam = (pts - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]  # [n, 3] in camera axes
    return cam[:, :2] / cam[:, 2:]


def matches_of(
    poses: dict[str, np.ndarray], pts: np.ndarray, noise_px: float = 0.0, seed: int = 0
) -> list[PairMatches]:
    """Every pair of neighbouring views (ring distance <= 2)
    matched on the projections of ``pts``."""
    rng = np.random.default_rng(seed)
    names = sorted(poses)
    out = []
    for i, a in enumerate(names):
        for j in range(i + 1, len(names)):
            if min(j - i, len(names) - (j - i)) > 2:
                continue
            b = names[j]
            xy1 = project(poses[a], pts) + rng.normal(0, noise_px / FOCAL, (len(pts), 2))
            xy2 = project(poses[b], pts) + rng.normal(0, noise_px / FOCAL, (len(pts), 2))
            out.append(PairMatches(a, b, xy1, xy2))
    return out


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.7, 0.7, (200, 3))
    poses = ring_of_cameras(12)
    return poses, pts, matches_of(poses, pts, noise_px=0.3)


def test_sampson_distance_of_a_vertical_offset_under_a_sideways_baseline():
    # R = I, t = (1, 0, 0): E = [t]_x, x2^T E x1 = y1 - y2, the four gradient terms are 0, 1, 0, 1:
    # the Sampson distance is |y1 - y2| / sqrt(2) exactly.
    e = conf.skew(np.array([1.0, 0.0, 0.0]))
    xy1 = np.array([[0.1, 0.2], [-0.3, 0.05], [0.0, 0.0]])
    xy2 = xy1 + np.array([[0.5, 0.01], [-0.2, 0.0], [0.0, -0.03]])
    np.testing.assert_allclose(
        conf.sampson_distance(xy1, xy2, e), np.array([0.01, 0.0, 0.03]) / np.sqrt(2), atol=1e-15
    )


def test_essential_from_poses_annihilates_true_matches(scene):
    poses, pts, _ = scene
    a, b = poses["v00"], poses["v03"]
    d = conf.sampson_distance(project(a, pts), project(b, pts), conf.essential_from_poses(a, b))
    assert d.max() < 1e-12
    # Scale-free: a similarity of the whole scene leaves E (up to scale)
    # and the distances unchanged.
    sim = Sim3(2.5, random_rotation(np.random.default_rng(1)), np.array([1.0, -2.0, 0.5]))
    a2, b2 = sim.apply_pose(a[None])[0], sim.apply_pose(b[None])[0]
    assert (
        conf.sampson_distance(
            project(a, pts), project(b, pts), conf.essential_from_poses(a2, b2)
        ).max()
        < 1e-12
    )


def test_a_planted_wrong_view_is_the_one_flagged(scene):
    poses, _, pairs = scene
    wrong = dict(poses)
    tilt = np.eye(4)
    tilt[:3, :3] = Sim3(1.0, random_rotation(np.random.default_rng(2)), np.zeros(3)).rotation
    wrong["v05"] = (
        poses["v05"] @ tilt
    )  # rotated in place about its centre: a pose 'registered' wrongly
    cfg = conf.ConfidenceConfig()
    right = conf.assess("global", poses, pairs, FOCAL, len(poses), cfg)
    assert (
        right.passed
        and right.n_trusted == 12
        and min(v["agreement"] for v in right.views.values()) > 0.95
    )
    bad = conf.assess("global", wrong, pairs, FOCAL, len(poses), cfg)
    assert [n for n, v in bad.views.items() if not v["trusted"]] == ["v05"]
    assert bad.views["v05"]["agreement"] < 0.05
    # Its 4 neighbours lose the matches shared with it: 3 of their 4 pairs still fit.
    for n in ("v03", "v04", "v06", "v07"):
        assert bad.views[n]["agreement"] == pytest.approx(0.75, abs=0.03)
    assert bad.passed  # 11 of 12 trusted >= 90%
    v = conf.verdicts(bad, None, {}, cfg)
    assert v["v05"]["verdict"] == "flagged" and "fit the recovered poses" in v["v05"]["reason"]
    assert sum(x["verdict"] == "flagged" for x in v.values()) == 1


def test_half_the_views_wrong_fails_the_reconstruction_and_the_other_is_kept(scene):
    poses, _, pairs = scene
    garbled = dict(poses)
    rng = np.random.default_rng(3)
    for n in list(poses)[::2]:
        tilt = np.eye(4)
        tilt[:3, :3] = random_rotation(rng)
        garbled[n] = poses[n] @ tilt
    cfg = conf.ConfidenceConfig()
    g = conf.assess("global", garbled, pairs, FOCAL, 12, cfg)
    i = conf.assess("incremental", poses, pairs, FOCAL, 12, cfg)
    assert not g.passed and i.passed
    assert conf.better(g, i) is i and conf.better(i, g) is i


def test_a_view_without_verified_pairs_is_not_trusted(scene):
    poses, _, pairs = scene
    lonely = {**poses, "stray": poses["v00"]}
    a = conf.assess("global", lonely, pairs, FOCAL, 13, conf.ConfidenceConfig())
    assert a.views["stray"] == {
        "n_pairs": 0,
        "n_matches": 0,
        "n_consistent": 0,
        "agreement": 0.0,
        "trusted": False,
    }


def test_mapper_agreement_measures_a_view_moved_in_one_reconstruction(scene):
    poses, _, _ = scene
    sim = Sim3(0.3, random_rotation(np.random.default_rng(4)), np.array([5.0, 1.0, -1.0]))
    other = {n: sim.apply_pose(p[None])[0] for n, p in poses.items()}
    turn = np.eye(4)
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    turn[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    other["v07"] = other["v07"] @ turn  # 10 degrees about its own optical axis
    ag = conf.mapper_agreement(poses, other)
    assert ag["v07"]["rotation_diff_deg"] == pytest.approx(10.0, abs=1e-6)
    assert max(a["rotation_diff_deg"] for n, a in ag.items() if n != "v07") < 1e-6
    assert max(a["centre_diff"] for a in ag.values()) < 1e-9
    # Both reconstructions trust the view and place it 10 degrees apart: flagged,
    # the other mapper named.
    cfg = conf.ConfidenceConfig()
    a = conf.Assessment(
        "global",
        {n: {"agreement": 1.0, "n_pairs": 4, "n_matches": 100, "trusted": True} for n in poses},
        12,
        True,
    )
    b = conf.Assessment("incremental", dict(a.views), 12, True)
    v = conf.verdicts(a, b, ag, cfg)
    assert (
        v["v07"]["verdict"] == "flagged"
        and "incremental mapper places it 10.0 deg" in v["v07"]["reason"]
    )
    assert sum(x["verdict"] == "flagged" for x in v.values()) == 1
    # If the other reconstruction failed its own check, its disagreement says nothing.
    assert (
        conf.verdicts(a, conf.Assessment("incremental", b.views, 12, False), ag, cfg)["v07"][
            "verdict"
        ]
        == "trusted"
    )


def test_a_mapper_that_differs_as_a_whole_flags_no_view():
    # The other mapper folded most of the views: that singles out none of the kept ones.
    names = [f"v{k:02d}" for k in range(12)]
    views = {n: {"agreement": 1.0, "n_pairs": 4, "n_matches": 100, "trusted": True} for n in names}
    a, b = (
        conf.Assessment("global", views, 12, True),
        conf.Assessment("incremental", views, 12, True),
    )
    far = {"rotation_diff_deg": 56.0, "centre_diff": 0.8}
    near = {"rotation_diff_deg": 0.1, "centre_diff": 0.01}
    folded = {n: far if k >= 3 else near for k, n in enumerate(names)}  # 9 of 12 apart
    v = conf.verdicts(a, b, folded, conf.ConfidenceConfig())
    assert all(x["verdict"] == "trusted" for x in v.values())
    assert "places 9 of 12 shared views elsewhere" in v["v05"]["reason"]
    local = {n: far if k < 2 else near for k, n in enumerate(names)}  # 2 of 12 apart
    v = conf.verdicts(a, b, local, conf.ConfidenceConfig())
    assert [n for n, x in v.items() if x["verdict"] == "flagged"] == ["v00", "v01"]


def _turned_about_z(pose: np.ndarray, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    turn = np.eye(4)
    turn[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    return turn @ pose


def test_a_fold_is_caught_whole_though_its_interior_views_agree(scene):
    poses, _, pairs = scene
    # Five neighbouring views moved together 56 deg around the ring's axis: their pairs with each
    # other still fit, the six strong pairs across both seams do not.
    group = ["v03", "v04", "v05", "v06", "v07"]
    folded = {n: _turned_about_z(p, 56.0) if n in group else p for n, p in poses.items()}
    cfg = conf.ConfidenceConfig()
    plain = conf.agreement_of_views(folded, conf.pair_fits(folded, pairs, FOCAL, cfg.epipolar_px))
    # what the per-view rule alone sees: the interior views fit at 75 % or more
    assert all(plain[n]["agreement"] >= cfg.min_view_agreement for n in ("v04", "v05", "v06"))
    a = conf.assess("global", folded, pairs, FOCAL, 12, cfg)
    assert sorted(n for n, v in a.views.items() if "fold" in v) == group
    untrusted = {n for n, v in a.views.items() if not v["trusted"]}
    assert set(group) <= untrusted and untrusted - set(group) <= {"v01", "v02", "v08", "v09"}
    v = conf.verdicts(a, None, {}, cfg)
    assert "placed as a group apart from the other 7" in v["v05"]["reason"]
    assert "6 strong pairs" in v["v05"]["reason"]
    assert not a.passed
    # The right poses have one group: nothing is folded.
    assert (
        conf.folded_groups(list(poses), conf.pair_fits(poses, pairs, FOCAL, cfg.epipolar_px), cfg)
        == {}
    )


def test_a_group_joined_only_by_weak_pairs_is_left_to_the_per_view_check(scene):
    poses, pts, _ = scene
    few = matches_of(poses, pts[:20])  # 20 matches per pair: below strong_pair_matches
    group = ["v03", "v04", "v05"]
    folded = {n: _turned_about_z(p, 56.0) if n in group else p for n, p in poses.items()}
    cfg = conf.ConfidenceConfig()
    assert (
        conf.folded_groups(list(folded), conf.pair_fits(folded, few, FOCAL, cfg.epipolar_px), cfg)
        == {}
    )


def test_the_html_report_renders_the_confidence_table(tmp_path):
    c = {
        "enabled": True,
        "verdict": "flagged",
        "kept_mapper": "incremental",
        "n_trusted": 1,
        "n_flagged": 1,
        "distrusted": "drop",
        "decision": "the global mapper fails the check <b>",
        "views": [
            {
                "name": "r_000.png",
                "verdict": "trusted",
                "epipolar_agreement": 0.98,
                "n_pairs": 5,
                "n_points3D": 120,
                "mean_track_length": 4.2,
                "mean_reprojection_error_px": 0.25,
                "global_rotation_diff_deg": 0.3,
                "reason": "ok",
            },
            {
                "name": "r_001.png",
                "verdict": "flagged",
                "epipolar_agreement": 0.1,
                "n_pairs": 4,
                "n_points3D": 3,
                "mean_track_length": 2.0,
                "mean_reprojection_error_px": None,
                "global_rotation_diff_deg": None,
                "reason": "only 10% of its verified matches fit",
            },
        ],
    }
    page = pose_confidence_table({"confidence": c})
    assert page.count("<tr>") == 3 and "global rotation diff deg" in page and "&lt;b&gt;" in page
    assert "<td>r_001.png</td><td>flagged</td><td>0.100</td>" in page and "&mdash;" in page
    assert pose_confidence_table({"confidence": {"enabled": False}}) == ""
    # the lineage's pose entry may carry only data_dir: the table comes from its pose_report.json
    (tmp_path / "pose_report.json").write_text(json.dumps({"confidence": c}))
    rows = stage_rows(
        {"pose": {"data_dir": str(tmp_path)}, "train": {}},
        {"n_views": 1, "image_size": [8, 8], "render_s_median": 0.1},
    )
    assert "id='pose-confidence'" in rows
