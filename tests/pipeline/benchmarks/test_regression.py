"""The regression benchmark's verdicts: tolerances from the measured spread, and the comparison."""

from __future__ import annotations

import pytest

from pipeline.benchmarks import regression as bench

TOL = {
    "psnr": 0.3,
    "ssim": 0.01,
    "pose_rot_deg": 0.15,
    "synth_ratio": 0.35,
    "pose_ratio": 0.35,
    "train_ratio": 0.35,
    "render_ratio": 0.35,
}
CASE = {
    "psnr": 28.0,
    "ssim": 0.9,
    "pose_rot_deg": 0.2,
    "synth_ratio": 40.0,
    "pose_ratio": 25.0,
    "train_ratio": 200.0,
    "render_ratio": 1.0,
}


def _baseline(reference_s=(0.20, 0.20, 0.20)) -> dict:
    return {
        "cases": {"default": dict(CASE)},
        "tolerance": {"default": dict(TOL)},
        "reference_s": list(reference_s),
    }


def _current(reference_s=1.0, reference_s_after=1.0, **changes) -> dict:
    return {
        "reference_s": reference_s,
        "reference_s_after": reference_s_after,
        "cases": {"default": {**CASE, **changes}},
    }


def _verdicts(lines: list[str]) -> dict[str, str]:
    """metric -> verdict of the table rows (the first line is the header)."""
    return {line.split()[1]: line.split()[-1] for line in lines[1:] if len(line.split()) == 7}


def test_tolerances_are_three_spreads_or_the_floor():
    runs = [
        {"cases": {"default": {**CASE, "psnr": p, "pose_ratio": r, "train_ratio": t}}}
        for p, r, t in ((30.0, 100.0, 100.0), (30.2, 150.0, 110.0), (30.4, 50.0, 90.0))
    ]
    tol = bench.tolerances(runs)["default"]
    assert tol["psnr"] == pytest.approx(3 * 0.2)  # stdev of 30.0, 30.2, 30.4 is 0.2 dB
    assert tol["pose_ratio"] == pytest.approx(
        3 * 50.0 / 100.0
    )  # ratios: relative spread (stdev / mean)
    assert tol["train_ratio"] == TOL["train_ratio"]  # 3 x 10 % is below the 35 % floor
    assert tol["ssim"] == TOL["ssim"]  # no spread at all: the floor
    assert (
        bench.tolerances(runs[:1])["default"]["psnr"] == TOL["psnr"]
    )  # one run: no spread measured


@pytest.mark.parametrize(
    "changes, metric, verdict",
    [
        ({"psnr": 28.0 - 0.29}, "psnr", "ok"),  # worse, inside the tolerance
        ({"psnr": 28.0 - 0.31}, "psnr", "REGRESSION"),
        ({"psnr": 28.0 + 5.0}, "psnr", "ok"),  # better is never a regression
        ({"pose_rot_deg": 0.2 + 0.16}, "pose_rot_deg", "REGRESSION"),  # lower is better
        ({"train_ratio": 200.0 * 1.34}, "train_ratio", "ok"),  # ratios: relative to the baseline
        ({"train_ratio": 200.0 * 1.36}, "train_ratio", "REGRESSION"),
        ({"train_ratio": 200.0 * 0.5}, "train_ratio", "ok"),
    ],
)
def test_compare_flags_only_a_change_for_the_worse_beyond_the_tolerance(changes, metric, verdict):
    lines, failed = bench.compare(_current(**changes), _baseline())
    assert _verdicts(lines)[metric] == verdict
    assert failed == (verdict == "REGRESSION")


def test_compare_fails_when_a_case_is_missing():
    current = _current()
    current["cases"] = {}
    lines, failed = bench.compare(current, _baseline())
    assert failed and any("default" in line and "missing" in line for line in lines)


def test_compare_detects_the_machine_speed_drifting_during_the_suite():
    # The baseline runs' reference times spread by 5 % (3 x: 15 %, above the 10 % floor).
    base = _baseline(reference_s=(0.95, 1.0, 1.05))
    assert bench.drift_tolerance(base["reference_s"]) == pytest.approx(3 * 0.05)
    lines, failed = bench.compare(_current(reference_s=1.0, reference_s_after=1.10), base)
    assert not failed and _verdicts(lines)["reference_s"] == "ok"
    # 30 % slower after the suite than before: every time ratio is suspect, even if each looks fine.
    lines, failed = bench.compare(_current(reference_s=1.0, reference_s_after=1.30), base)
    assert failed and _verdicts(lines)["reference_s"] == "DRIFT"
    assert all(v == "ok" for k, v in _verdicts(lines).items() if k != "reference_s")
    assert "+30%" in lines[-1] and "not comparable" in lines[-1]
    # Faster after than before counts the same way.
    assert bench.compare(_current(reference_s=1.0, reference_s_after=0.70), base)[1]
    # Without a spread in the baselines the floor applies.
    assert bench.drift_tolerance([0.2]) == bench.REFERENCE_DRIFT_FLOOR
    assert bench.compare(
        _current(reference_s=1.0, reference_s_after=1.12), _baseline(reference_s=[1.0])
    )[1]


def test_case_config_is_the_fast_preset_with_the_case_budget():
    cfg = bench.case_config(bench.SUITE[0])
    assert cfg.preset == "fast"
    assert (cfg.train.iters, cfg.train.lr_decay_steps, cfg.train.seed, cfg.data.downscale) == (
        400,
        400,
        0,
        2,
    )
    assert cfg.train.minutes is None and cfg.train.val_every == 0 and cfg.train.ckpt_every == 0


def test_foreign_layout_cases_have_their_own_names_and_no_pose_figures():
    names = [bench.case_name(c) for c in bench.SUITE]
    assert len(set(names)) == len(names) and "default-blender" in names and "default" in names
    assert (
        bench.median_or_none([None, None]) is None and bench.median_or_none([3.0, None, 1.0]) == 2.0
    )


def test_a_case_without_a_baseline_is_reported_not_silently_skipped():
    base = {"cases": {"default": {"psnr": 28.0}}, "tolerance": {"default": {"psnr": 0.3}}}
    now = {
        "reference_s": 1.0,
        "cases": {"default": {"psnr": 28.1}, "default-blender": {"psnr": 27.9}},
    }
    lines, failed = bench.compare(now, base)
    assert not failed and any("default-blender" in ln and "no baseline yet" in ln for ln in lines)
