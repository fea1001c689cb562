"""The time cap: a run whose steps would pass its preset's cap trains for the cap instead."""

from __future__ import annotations

import json

import pytest

from nerf import config as C
from nerf.engine.budget import PACE_AT_STEP, PACE_FROM_STEP, capped_schedule
from nerf.engine.step import lr_at
from nerf.trainer import train
from pipeline.commands.main import build_parser
from pipeline.commands.train import config_from_args
from tests.helpers import tiny_mlp

SPAN = PACE_AT_STEP - PACE_FROM_STEP


def _paced(seconds_per_step: float) -> tuple[float, float]:
    """Training seconds at the two timed steps of a run that takes ``seconds_per_step``."""
    return PACE_FROM_STEP * seconds_per_step, PACE_AT_STEP * seconds_per_step


def test_a_run_that_fits_its_cap_keeps_its_steps():
    t = C.TrainConfig(iters=1500, max_minutes=8.0)
    kept, d = capped_schedule(t, *_paced(0.3))  # 1500 x 0.3 s = 7.5 min
    assert kept is t and d["value"] == "steps" and "within the 8-minute cap" in d["reason"]
    assert "about 7.5 min" in d["reason"]


def test_a_run_past_its_cap_trains_for_the_cap_with_the_time_decay():
    t = C.TrainConfig(iters=1500, max_minutes=8.0, lr=1e-2, lr_final=1e-3)
    capped, d = capped_schedule(t, *_paced(0.72))  # 18 min at 0.72 s a step
    assert capped.minutes == 8.0 and capped.lr_schedule == "time" and capped.iters == 1500
    assert d["value"] == "8 min" and "about 18.0 min" in d["reason"]
    assert "about 666 steps" in d["reason"]  # 480 s / 0.72 s
    # the learning rate reaches its final value at the cap, whatever the step
    assert lr_at(600, capped, 480.0) == pytest.approx(1e-3)
    assert lr_at(600, capped, 240.0) == pytest.approx(1e-2 * 0.1**0.5)


def test_steps_or_minutes_of_the_runs_own_are_not_capped():
    t = C.TrainConfig(iters=1500, minutes=30.0, max_minutes=8.0)
    kept, d = capped_schedule(t, *_paced(2.0))
    assert kept is t and d["value"] == "30 min"
    kept, d = capped_schedule(C.TrainConfig(iters=10**6), *_paced(2.0))
    assert kept.minutes is None and d["value"] == "steps" and "no time cap" in d["reason"]


def test_the_cap_covers_the_setup_before_the_first_step():
    t = C.TrainConfig(iters=1500, max_minutes=8.0)
    capped, d = capped_schedule(t, *_paced(0.3), setup_seconds=120.0)  # 2 + 7.5 min
    assert capped.minutes == pytest.approx(6.0) and capped.lr_schedule == "time"
    assert d["value"] == "6 min" and "after 120 s of setup" in d["reason"]
    assert "about 1200 steps" in d["reason"]  # 360 s / 0.3 s
    kept, d = capped_schedule(t, *_paced(0.2), setup_seconds=120.0)  # 2 + 5 min
    assert kept is t and "after 120 s of setup, within the 8-minute cap" in d["reason"]
    # a setup longer than the cap still leaves the run half of it
    capped, _ = capped_schedule(t, *_paced(0.3), setup_seconds=600.0)
    assert capped.minutes == pytest.approx(4.0)


def test_the_pace_is_read_between_the_timed_steps_not_from_the_start():
    # slow first steps (kernel caches, the first occupancy grid) do not set the pace
    t = C.TrainConfig(iters=1000, max_minutes=8.0)
    kept, _ = capped_schedule(t, 100.0, 100.0 + SPAN * 0.3)  # 0.3 s a step after a slow start
    assert kept is t  # 100 s + 960 x 0.3 s = 6.5 min


def test_the_cli_caps_the_preset_and_lifts_the_cap_for_asked_steps_or_minutes():
    parse = build_parser().parse_args
    base = ["train", "d", "--out", "/nonexistent/r"]
    assert config_from_args(parse(base)).train.max_minutes == C.get_preset("fast").train.max_minutes
    assert config_from_args(parse([*base, "--iters", "5"])).train.max_minutes is None
    assert config_from_args(parse([*base, "--minutes", "3"])).train.max_minutes is None
    cfg = config_from_args(parse([*base, "--iters", "5", "--max-minutes", "2"]))
    assert cfg.train.max_minutes == 2.0 and cfg.train.iters == 5


def test_a_capped_run_records_the_decision_and_stops_at_the_cap(default_tiny, tmp_path):
    cfg = C.replace(
        tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
        train={"iters": 60, "batch_rays": 64, "ckpt_every": 0, "val_every": 0, "max_minutes": 1e-4},
    )
    res = train(cfg, default_tiny, tmp_path / "run")
    assert res.steps == PACE_AT_STEP  # 6 ms of cap: spent when the schedule is decided
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    (d,) = [d for d in meta["decisions"] if d["name"] == "schedule"]
    # the loading took more than the cap: the run keeps half of it
    assert d["value"] == "5e-05 min" and "past the 0.0001-minute cap" in d["reason"]
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    assert saved["minutes"] == 5e-5 and saved["lr_schedule"] == "time"  # a resume keeps it
