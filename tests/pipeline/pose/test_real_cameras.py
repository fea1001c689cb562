"""The pose stage on real-camera problems, end to end with COLMAP on code-made datasets whose truth
says which poses are wrong: the truth-free confidence check (and its fallback to the other mapper),
lens distortion (known and estimated; both undistortion conventions) and the CLI flags."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.commands import pose as pose_cli
from pipeline.commands.main import main
from pipeline.core.conventions import Pinhole
from pipeline.core.distortion import Distortion
from pipeline.pose import PoseConfig, PoseError, run_pose, stage
from pipeline.pose.colmap import Component, SfmResult, camera_spec_from_pinhole
from pipeline.pose.inputs import prepare_input
from pipeline.pose.stage import pinhole_from_colmap_camera
from synth.dataset import RenderConfig, synthesize
from tests.pipeline.pose.lens import distorted_copy


@pytest.fixture(scope="module")
def default_20(tmp_path_factory):
    """20 views at 256x256 of the default scene: the global mapper registers all 20 with 0.46 px
    reprojection error and puts half of them 10-73 degrees off (measured)."""
    out = tmp_path_factory.mktemp("ds") / "default20"
    synthesize("default", out, RenderConfig(res=256, views=20, spp=32, seed=0))
    return out


@pytest.mark.slow  # two COLMAP runs on a 20-view render (~35 s)
def test_wrong_global_poses_are_caught_and_the_incremental_ones_kept(default_20, tmp_path):
    # Without the check the global mapper's reconstruction is delivered:
    # half of its poses are wrong.
    off = run_pose(default_20, tmp_path / "off", PoseConfig(mapper="global", confidence=False))
    assert off["mapper"] == "global" and off["confidence"] == {"enabled": False}
    assert off["truth"]["summary"]["n_correct"] <= 14
    # With it, the global reconstruction fails the check (the database's matches do not fit it) and
    # the incremental mapper's, which they fit, is kept: the delivered poses are right.
    on = run_pose(default_20, tmp_path / "on", PoseConfig(mapper="global"))
    c = on["confidence"]
    assert c["requested_mapper"] == "global" and c["kept_mapper"] == "incremental" and c["fallback"]
    assert not c["mappers"]["global"]["passed"] and c["mappers"]["incremental"]["passed"]
    assert on["mapper"] == "incremental" and on["truth"]["summary"]["n_correct"] >= 18
    assert on["truth"]["summary"]["rotation_error_deg"]["max"] < 2.0
    row = c["views"][0]
    assert {
        "name",
        "verdict",
        "reason",
        "epipolar_agreement",
        "n_pairs",
        "n_points3D",
        "mean_track_length",
        "mean_reprojection_error_px",
        "global_rotation_diff_deg",
        "global_centre_diff",
    } <= set(row)
    # Against the truth, the check flags most of the global mapper's wrong views.
    g = on["truth"]["confidence_check"]["mappers"]["global"]
    assert g["n_wrong"] >= 6 and g["n_wrong_flagged"] >= 0.6 * g["n_wrong"]
    meta = json.loads((tmp_path / "on" / "meta.json").read_text())
    assert meta["mapper"] == "incremental" and meta["confidence"]["fallback"]
    t = json.loads((tmp_path / "on" / "transforms.json").read_text())
    assert len(t["frames"]) == on["n_delivered"] == 20 - c["n_flagged"]


@pytest.fixture(scope="module")
def multi_24(tmp_path_factory):
    """24 views at 256x256 of the occluding multi-object scene: the global mapper puts one view 21
    degrees off and the other 23 right (measured)."""
    out = tmp_path_factory.mktemp("ds") / "multi24"
    synthesize("multi", out, RenderConfig(res=256, views=24, spp=32, seed=0))
    return out


@pytest.mark.slow  # two COLMAP runs on a 24-view render (~30 s)
def test_distrusted_views_are_dropped_or_flagged(multi_24, tmp_path):
    flag = run_pose(multi_24, tmp_path / "flag", PoseConfig(distrusted="flag"))
    flagged = flag["confidence"]["flagged"]
    assert flagged, "the check flagged nothing: the planted failure of this scene is gone"
    truth = {v["name"]: v for v in flag["truth"]["views"]}
    assert all(not truth[n]["correct"] for n in flagged)  # every flagged view is wrong ...
    t = json.loads((tmp_path / "flag" / "transforms.json").read_text())
    assert [f["colmap_name"] for f in t["frames"] if f.get("pose_trusted") is False] == flagged
    assert len(t["frames"]) == flag["n_registered"]
    drop = run_pose(multi_24, tmp_path / "drop", PoseConfig())
    t = json.loads((tmp_path / "drop" / "transforms.json").read_text())
    assert not {f["colmap_name"] for f in t["frames"]} & set(flagged)
    assert drop["dropped_distrusted"] == sorted(flagged) and drop["n_delivered"] == len(t["frames"])
    # ... and the delivered views are all right
    delivered = [v for v in drop["truth"]["views"] if v["registered"]]
    assert all(v["correct"] for v in delivered) and len(delivered) == drop["n_delivered"]


@pytest.fixture(scope="module")
def lens_k4(sfm_default, tmp_path_factory):
    """The 32-view default scene through a pincushion lens k1 = 0.4 (corners move by ~20 px)."""
    return distorted_copy(
        sfm_default, tmp_path_factory.mktemp("ds") / "k4", Distortion(k1=0.4), sub=1
    )


@pytest.mark.slow  # three COLMAP runs (~40 s) and a distorted copy of 32 views
def test_a_distorted_lens_known_and_estimated(lens_k4, tmp_path):
    # Known intrinsics with distortion: a fixed OPENCV camera; undistorted images and a pinhole out.
    known = run_pose(lens_k4, tmp_path / "known", PoseConfig())
    assert known["camera_model"]["model"] == "OPENCV" and known["camera_model"]["fixed"]
    assert known["truth"]["summary"]["rotation_error_deg"]["mean"] < 1.0
    t = json.loads((tmp_path / "known" / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and t["undistorted_from"]["k1"] == 0.4
    # Estimated: a pinhole absorbs the lens into a wrong focal length; OPENCV recovers both.
    pin = run_pose(
        lens_k4,
        tmp_path / "pin",
        PoseConfig(intrinsics="estimate", camera_model="pinhole", confidence=False),
    )
    cv = run_pose(
        lens_k4,
        tmp_path / "cv",
        PoseConfig(
            intrinsics="estimate", camera_model="opencv", undistort="rays", confidence=False
        ),
    )
    ip, ic = pin["truth"]["intrinsics"], cv["truth"]["intrinsics"]
    assert abs(ip["focal_error_pct"]) > 10 and ip["k1_error_pct"] == 100.0
    # OPENCV's focal within 6 % (5.06 % on 2026-12-22's machine, at 14ee624 and after)
    assert abs(ic["focal_error_pct"]) < 6 and ic["k1_error_pct"] < 30
    assert ic["principal_point_error_px"] == pytest.approx(
        0.0, abs=1e-9
    )  # not refined (COLMAP's default)
    t = json.loads((tmp_path / "cv" / "transforms.json").read_text())
    assert t["camera_model"] == "OPENCV" and t["k1"] == pytest.approx(ic["k1"]["estimated"])
    assert set(t) >= {"k1", "k2", "k3", "k4", "p1", "p2"}


@pytest.mark.slow  # two COLMAP runs (~15 s)
def test_auto_keeps_a_pinhole_for_a_pinhole_camera(sfm_default, tmp_path):
    r = run_pose(
        sfm_default, tmp_path / "auto", PoseConfig(intrinsics="estimate", confidence=False)
    )
    cm = r["camera_model"]
    assert cm["requested"] == "auto" and cm["model"] == "PINHOLE"
    e = cm["mean_reprojection_error_px"]
    assert (
        e["OPENCV"] > (1 - PoseConfig().distortion_gain) * e["PINHOLE"]
    )  # the error did not drop materially
    assert "not kept" in cm["reason"]
    t = json.loads((tmp_path / "auto" / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and "k1" not in t


def _pose_flags(cfg) -> tuple:
    """The settings ``nerflab pose``'s camera and view-rejection flags set."""
    return cfg.camera_model, cfg.undistort, cfg.reject_blurry, cfg.confidence, cfg.distrusted


def test_cli_flags_reach_the_config(tmp_path, monkeypatch):
    seen = {}

    def fake(data_dir, out, cfg, truth_dir=None):
        seen["cfg"], seen["truth"] = cfg, truth_dir
        raise PoseError("stopped before COLMAP")

    monkeypatch.setattr(pose_cli, "run_pose", fake)
    (tmp_path / "in").mkdir()
    args = [
        "pose",
        str(tmp_path / "in"),
        "--out",
        str(tmp_path / "o"),
        "--camera-model",
        "opencv",
        "--undistort",
        "rays",
        "--no-reject-blurry",
        "--confidence",
        "off",
        "--distrusted",
        "flag",
        "--truth",
        str(tmp_path / "t"),
    ]
    assert main(args) == 2 and seen["truth"] == str(tmp_path / "t")
    assert _pose_flags(seen["cfg"]) == ("opencv", "rays", False, False, "flag")
    main(["pose", str(tmp_path / "in"), "--out", str(tmp_path / "o")])
    assert _pose_flags(seen["cfg"]) == ("auto", "images", None, True, "drop")  # the defaults


def test_known_distortion_a_pinhole_cannot_hold_is_refused(tiny_sphere, tmp_path):
    data = tmp_path / "lens"
    shutil.copytree(tiny_sphere, data)
    t = json.loads((data / "transforms.json").read_text())
    t.update({"k1": 0.05, "camera_model": "OPENCV"})
    (data / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(
        PoseError, match=r"transforms.json: camera_model='pinhole' would drop the known distortion"
    ):
        run_pose(data, tmp_path / "out", PoseConfig(camera_model="pinhole"))
    t.update({"k3": 0.01})
    (data / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(
        PoseError,
        match=(
            r"transforms.json: k3 = 0.01, k4 = 0.0: "
            r"COLMAP's OPENCV model has k1, k2, p1, p2 only"
        ),
    ):
        run_pose(data, tmp_path / "out", PoseConfig())
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def phone_capture(tmp_path_factory):
    """``synth --scene capture`` at 256x256: a bare folder of JPEGs through a barrel lens
    (k1 = -0.08), exposure and white-balance drift, noise, 0.6 px motion blur;
    the truth apart in truth/."""
    out = tmp_path_factory.mktemp("ds") / "capture"
    synthesize(
        "capture", out, RenderConfig(res=256, spp=32, seed=0, layout="capture", jpeg_quality=90)
    )
    return out


@pytest.mark.slow  # a 40-view capture render (~50 s) and one COLMAP run (~25 s)
def test_a_phone_capture_gets_its_lens_from_the_data(phone_capture, tmp_path):
    r = run_pose(
        phone_capture / "images",
        tmp_path / "pose",
        PoseConfig(intrinsics="estimate"),
        truth_dir=phone_capture / "truth",
    )
    cm = r["camera_model"]
    assert (
        cm["model"] == cm["chosen"] == "RADIAL" and "kept" in cm["reason"]
    )  # the textured frame edges show the lens
    assert (
        cm["mean_reprojection_error_px"]["OPENCV"]
        > 0.97 * cm["mean_reprojection_error_px"]["RADIAL"]
    )
    ti = r["truth"]["intrinsics"]  # scored against truth/transforms.json
    assert ti["k1"]["true"] == -0.08 and ti["k1_error_pct"] < 20
    # the points triangulated again with the refined lens (colmap.retriangulate):
    # the issue's <= 0.5 %
    assert (
        cm["retriangulated"].startswith("points triangulated again")
        and abs(ti["focal_error_pct"]) < 0.5
    )
    assert r["truth"]["summary"]["n_correct"] == 40 and r["confidence"]["verdict"] == "trusted"
    assert (
        r["rejected_blurry"] == [] and len(r["blur"]) == 40
    )  # on for a bare folder; 0.6 px blur is not rejected
    t = json.loads((tmp_path / "pose" / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and t["undistorted_from"]["k1"] == pytest.approx(
        ti["k1"]["estimated"]
    )
    assert t["frames"][0]["file_path"].endswith(".png")  # undistorted images are written as PNG
    meta = json.loads((tmp_path / "pose" / "meta.json").read_text())
    assert meta["truth"] == str(
        (phone_capture / "truth").resolve()
    )  # the eval stage scores against it


def test_truth_kept_apart_is_matched_by_file_stem(tiny_sphere, tmp_path):
    # a bare folder of JPEG-named copies, the truth (PNG names) elsewhere
    shots = tmp_path / "shots"
    shots.mkdir()
    for p in sorted((tiny_sphere / "images").glob("*.png")):
        shutil.copy(p, shots / (p.stem + ".jpg"))
    inp = prepare_input(
        shots, PoseConfig(intrinsics="estimate", reject_blurry=False), truth_dir=tiny_sphere
    )
    t = json.loads((tiny_sphere / "transforms.json").read_text())
    assert (
        inp.truth["fl_x"] == t["fl_x"] and inp.transforms is None
    )  # scored against, never used to pose
    true = {Path(f["file_path"]).stem: f["transform_matrix"] for f in t["frames"]}
    assert all(fr.true_pose.tolist() == true[Path(fr.name).stem] for fr in inp.frames)
    with pytest.raises(PoseError, match=r"empty: no transforms.json with the true cameras"):
        run_pose(
            shots, tmp_path / "out", PoseConfig(intrinsics="estimate"), truth_dir=tmp_path / "empty"
        )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "model, params, expected",
    [
        (
            "SIMPLE_RADIAL",
            [300.0, 64.5, 60.5, -0.05],
            Pinhole(300.0, 300.0, 64.5, 60.5, 128, 120, Distortion(k1=-0.05)),
        ),
        (
            "OPENCV",
            [300.0, 310.0, 64.5, 60.5, -0.05, 0.01, 0.001, -0.002],
            Pinhole(
                300.0,
                310.0,
                64.5,
                60.5,
                128,
                120,
                Distortion(k1=-0.05, k2=0.01, p1=0.001, p2=-0.002),
            ),
        ),
    ],
)
def test_colmap_cameras_with_a_lens_keep_it(model, params, expected):
    assert (
        pinhole_from_colmap_camera({"model": model, "params": params, "width": 128, "height": 120})
        == expected
    )


def test_known_intrinsics_become_a_fixed_colmap_camera():
    lens = Pinhole(300.0, 300.0, 64.0, 60.0, 128, 120, Distortion(k1=-0.05, p2=0.001))
    spec = camera_spec_from_pinhole(lens)
    assert (spec.model, spec.params, spec.refine_focal, spec.refine_extra) == (
        "OPENCV",
        (300.0, 300.0, 64.0, 60.0, -0.05, 0.0, 0.0, 0.001),
        False,
        False,
    )
    assert camera_spec_from_pinhole(lens.undistorted).model == "PINHOLE"
    sr = camera_spec_from_pinhole(lens.undistorted, "SIMPLE_RADIAL", refine_extra=True)
    assert (sr.params, sr.refine_focal, sr.refine_extra) == ((300.0, 64.0, 60.0, 0.0), False, True)
    with pytest.raises(ValueError, match="SIMPLE_RADIAL .* cannot hold"):
        camera_spec_from_pinhole(lens, "SIMPLE_RADIAL")


def test_the_second_pass_over_the_lens_stands_down_when_colmap_fails_or_a_view_is_lost(monkeypatch):
    """A lens whose second pass COLMAP refuses, or which loses a view,
    keeps its refinement in place."""

    def comp(names):
        return Component(
            {n: np.eye(4) for n in names},
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0),
            0.3,
            {"model": "RADIAL", "params": [250.0, 128.0, 128.0, -0.08, 0.01]},
        )

    refined, result = comp(["a", "b", "c"]), SfmResult([])
    outcomes = {
        "fails": ValueError("Check failed"),
        "loses": comp(["a", "b"]),
        "keeps": comp(["a", "b", "c"]),
    }

    def fake(res, c):
        out = outcomes[case]
        if isinstance(out, Exception):
            raise out
        return out, 1.0

    monkeypatch.setattr(stage, "retriangulate", fake)
    for case, (same, why) in {
        "fails": (True, "COLMAP failed (Check failed)"),
        "loses": (True, "registered 2 of the 3"),
        "keeps": (False, "triangulated again"),
    }.items():
        kept, note = stage._retriangulated(result, refined)
        assert (kept is refined) == same and why in note, case
