"""The capture study's plan: every artefact alone, all together, and each handling feature switched
off where it handles an artefact; the synth arguments render exactly the capture each case names."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from pipeline.commands import synth as synth_cli
from pipeline.commands.main import build_parser
from pipeline.commands.studies import capture_study as capture_study_cli
from pipeline.studies import artefact_study as S
from synth.artefacts import CaptureSpec
from synth.scene import get_scene


def _parsed(args: list[str]) -> tuple[CaptureSpec, int | None]:
    """The capture and the JPEG quality synth renders for ``nerflab synth`` arguments."""
    a = build_parser().parse_args(args)  # the words of a nerflab synth, -q included
    scene = get_scene(a.scene)
    capture = synth_cli.capture_from_args(a, CaptureSpec() if a.clean else scene.capture)
    return capture, synth_cli.layout_from_args(a, scene)["jpeg_quality"]


def test_each_artefact_alone_and_all_together():
    cs = {c.name: c for c in S.cases()}
    assert list(cs) == [
        "clean",
        "distortion",
        "drift",
        "noise",
        "jpeg",
        "motion_blur",
        "defocus",
        "all",
        "no_drift",
    ]
    assert not cs["clean"].capture.active and cs["all"].capture == get_scene("capture").capture
    # the capture with exposure and white balance locked: every other artefact of the scene as it is
    no_drift = cs["no_drift"].capture
    assert (no_drift.exposure_stops, no_drift.white_balance) == (0.0, 0.0) and cs[
        "no_drift"
    ].jpeg == cs["all"].jpeg
    assert (
        dataclasses.replace(
            no_drift,
            exposure_stops=cs["all"].capture.exposure_stops,
            white_balance=cs["all"].capture.white_balance,
        )
        == cs["all"].capture
    )
    for name in ("distortion", "drift", "noise", "motion_blur", "defocus"):
        active = [
            k for k, v in vars(cs[name].capture).items() if v not in (0, 0.0, (0.0, 0.0, 0.0, 0.0))
        ]
        assert active, name
        assert len(active) <= 2  # one artefact (drift and noise have two parameters each)
    assert cs["jpeg"].jpeg == 90 and cs["clean"].jpeg is None and not cs["jpeg"].capture.active
    assert {a[0] for a in cs["all"].ablations} == {
        "pinhole-model",
        "no-appearance",
        "no-contraction",
        "no-distortion-loss",
    }


def test_synth_arguments_render_the_cases_capture(tmp_path):
    for case in S.cases():
        args = S.synth_args(case, tmp_path / case.name, 64, 8, 4)
        assert _parsed(args) == (case.capture, case.jpeg), (
            case.name
        )  # clean means PNG, not the scene's JPEG


def test_clean_drops_the_scenes_jpeg_unless_asked():
    p = argparse.ArgumentParser()
    synth_cli.add_arguments(p)
    scene = get_scene("capture")
    assert scene.jpeg_quality == 90

    def jpeg(*flags):
        return synth_cli.layout_from_args(
            p.parse_args(["--scene", "capture", "--out", "x", *flags]), scene
        )["jpeg_quality"]

    assert (
        jpeg(),
        jpeg("--clean"),
        jpeg("--clean", "--jpeg", "75"),
        jpeg("--layout", "nerflab"),
    ) == (90, None, 75, None)


def test_feature_switches_go_to_their_stage(tmp_path):
    case = next(c for c in S.cases() if c.name == "all")
    for variant, stage, extra in case.ablations:
        steps = S.plan_case(case, variant, (stage, extra), tmp_path, tmp_path / "data", 1.0, "fast")
        args = dict((s[0], s[2]) for s in steps)
        assert all(x in args[stage] for x in extra)
        other = "train" if stage == "pose" else "pose"
        assert not any(x in args[other] for x in extra)
        i = args["pose"].index("--truth")
        assert args["pose"][i + 1] == str(Path(tmp_path / "data" / "truth"))


def test_row_reads_the_reports_the_stages_write(tmp_path):
    import json

    d = tmp_path / "all-auto"
    for sub in ("pose", "eval", "nerf"):
        (d / sub).mkdir(parents=True)
    (d / "pose" / "pose_report.json").write_text(
        json.dumps(
            {
                "n_views": 48,
                "n_registered": 48,
                "n_delivered": 47,
                "camera_model": {"chosen": "RADIAL"},
                "truth": {
                    "summary": {"rotation_error_deg": {"mean": 0.13}, "n_correct": 46},
                    "intrinsics": {"focal_error_pct": 0.57, "k1_error_pct": 2.5},
                },
            }
        )
    )
    (d / "eval" / "metrics.json").write_text(
        json.dumps({"summary": {"psnr": 24.0, "psnr_lr": 25.5, "depth_abs_rel": 0.01}})
    )
    (d / "nerf" / "meta.json").write_text(
        json.dumps(
            {
                "train_seconds": 300.0,
                "steps": 781,
                "decisions": [
                    {"name": "contraction", "value": True},
                    {"name": "appearance", "value": False, "reason": "..."},
                    {"name": "view_dependence", "value": True, "reason": "probe ..."},
                ],
            }
        )
    )
    r = S.row("all", "auto", d)
    assert r["correct"] == 46
    assert (r["registered"], r["views"], r["rot_err_deg"], r["focal_err_pct"], r["k1_err_pct"]) == (
        47,
        48,
        0.13,
        0.57,
        2.5,
    )
    assert (r["camera_model"], r["psnr"], r["psnr_lr"], r["depth_abs_rel"], r["train_s"]) == (
        "RADIAL",
        24.0,
        25.5,
        0.01,
        300.0,
    )
    assert (r["appearance"], r["view_dependence"], r["steps"]) == (False, True, 781)
    assert "| False | True | 781 |" in S.table([r])


def test_study_runs_every_case_and_variant_then_tables_them(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(S, "run_steps", lambda steps, log: ran.extend(s[0] for s in steps) or {})
    rows = S.run_study(tmp_path / "study", res=32, views=8, spp=2, minutes=0.1, log=lambda *_: None)
    assert [(r["case"], r["variant"]) for r in rows][:2] == [
        ("clean", "auto"),
        ("clean", "no-contraction"),
    ]
    assert (
        len(rows) == 9 + 8
    )  # every case with auto; clean two features off, distortion and drift one, all four
    assert ran.count("synth") == 9 and ran.count("train") == 17
    assert (tmp_path / "study" / "table.md").read_text().count("\n") == 17 + 2


def test_a_failed_step_is_a_row_with_its_error_and_the_study_goes_on(tmp_path, monkeypatch):
    def steps(plan, log):
        if any("distortion-auto" in str(s[1]) and s[0] == "pose" for s in plan):
            raise S.StudyStepError("step 'pose' failed (exit 2)")
        return {}

    monkeypatch.setattr(S, "run_steps", steps)
    rows = S.run_study(tmp_path / "study", res=32, views=8, spp=2, minutes=0.1, log=lambda *_: None)
    assert len(rows) == 17
    failed = [r for r in rows if r["error"]]
    assert [(r["case"], r["variant"]) for r in failed] == [("distortion", "auto")]
    assert "Failed steps:" in (tmp_path / "study" / "table.md").read_text()


def test_variants_pick_the_runs_of_each_case(tmp_path, monkeypatch):
    """``--variants auto`` runs each case's decided run alone; an unknown variant is refused."""
    planned = []
    monkeypatch.setattr(
        S,
        "run_steps",
        lambda steps, log: planned.extend(s[0] + ":" + str(s[1]) for s in steps) or {},
    )
    S.run_study(
        tmp_path / "study",
        only=["all", "clean"],
        log=lambda *_: None,
        variants_only=["auto", "no-contraction"],
    )
    runs = sorted(
        {
            Path(p.split(":", 1)[1]).relative_to(tmp_path / "study").parts[0]
            for p in planned
            if not p.startswith("synth")
        }
    )
    assert runs == ["all-auto", "all-no-contraction", "clean-auto", "clean-no-contraction"]
    assert set(S.variant_names()) == {
        "auto",
        "pinhole-model",
        "no-appearance",
        "no-contraction",
        "no-distortion-loss",
    }
    p = argparse.ArgumentParser()
    capture_study_cli.add_arguments(p)
    assert (
        capture_study_cli.run(
            p.parse_args(["--out", str(tmp_path / "x"), "--variants", "auto,nope"])
        )
        != 0
    )


def test_a_partial_rerun_adds_to_the_table_and_new_settings_start_it_afresh(tmp_path, monkeypatch):
    monkeypatch.setattr(S, "run_steps", lambda steps, log: {})
    out = tmp_path / "study"
    S.run_study(out, only=["clean"], log=lambda *_: None)
    rows = S.run_study(out, only=["all"], variants_only=["auto"], log=lambda *_: None)
    assert [(r["case"], r["variant"]) for r in rows] == [
        ("clean", "auto"),
        ("clean", "no-contraction"),
        ("clean", "no-distortion-loss"),
        ("all", "auto"),
    ]
    import json

    assert len(json.loads((out / "results.json").read_text())["rows"]) == 4
    assert (out / "table.md").read_text().count("| clean |") == 3
    rows = S.run_study(
        out, only=["clean"], variants_only=["auto"], minutes=1.0, log=lambda *_: None
    )
    assert [(r["case"], r["variant"]) for r in rows] == [
        ("clean", "auto")
    ]  # other minutes: not the same table
