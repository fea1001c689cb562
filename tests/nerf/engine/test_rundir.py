"""The run directory: checkpoints, metrics,
and run directories written before the field config split."""

from __future__ import annotations

import json

import pytest
import torch

from nerf import config as C
from nerf.engine import rundir
from nerf.models.registry import make_model
from nerf.types import SceneBox
from tests.helpers import LEGACY_FAST_FIELD, LEGACY_PAPER_SMALL_FIELD

BOX = SceneBox((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def _old_run_dir(path, preset, legacy_field, field_changes):
    """A run directory as the trainer wrote it before the split: flat field table, meta,
    final.pt."""
    cfg = C.replace(C.get_preset(preset), field=field_changes)
    d = C.to_dict(cfg)
    d["field"] = {**legacy_field, **{k: v for k, v in field_changes.items() if k in legacy_field}}
    path.mkdir()
    (path / "config.json").write_text(json.dumps(d))
    (path / "meta.json").write_text(
        json.dumps({"stage": "train", "run_format": 1, "complete": True})
    )
    torch.manual_seed(0)
    model = make_model(cfg, BOX, (1.0, 1.0, 1.0))
    scene = {"box_lo": list(BOX.lo), "box_hi": list(BOX.hi), "background": [1.0, 1.0, 1.0]}
    (path / "checkpoints").mkdir()
    torch.save(
        {"step": 7, "model": model.state_dict(), "scene": scene, "config": d},
        path / "checkpoints" / "final.pt",
    )
    return cfg, model


@pytest.mark.parametrize(
    "preset,legacy,changes",
    [
        # old runs had no direction warm-up, an RGB colour head and no footprints
        # (keys they lack read as their defaults)
        (
            "fast",
            LEGACY_FAST_FIELD,
            {
                "levels": 2,
                "log2_table_size": 10,
                "hidden_width": 8,
                "dir_warmup_steps": 0,
                "color_basis": "rgb",
                "footprint": "off",
            },
        ),
        (
            "paper-small",
            LEGACY_PAPER_SMALL_FIELD,
            {"depth": 2, "width": 16, "skips": (1,), "color_width": 8},
        ),
    ],
)
def test_old_run_directories_still_load(tmp_path, preset, legacy, changes):
    cfg, model = _old_run_dir(tmp_path / "run", preset, legacy, changes)
    got_cfg, got, ckpt, meta = rundir.load_run(tmp_path / "run", device=torch.device("cpu"))
    assert got_cfg == cfg and type(got_cfg.field) is type(C.get_preset(preset).field)
    assert ckpt["step"] == 7 and meta["complete"] and not got.training
    for k, v in model.state_dict().items():
        assert torch.equal(got.state_dict()[k], v), k


def test_run_dir_errors(tmp_path):
    with pytest.raises(rundir.RunDirError, match="not a nerflab run"):
        rundir.load_run(tmp_path)
    rundir.write_config(tmp_path, C.get_preset("paper"))
    with pytest.raises(rundir.RunDirError, match="no checkpoint"):
        rundir.load_run(tmp_path)
    rundir.write_meta(tmp_path, {"run_format": 99})
    with pytest.raises(rundir.RunDirError, match="run format 99"):
        rundir.load_run(tmp_path)


def test_latest_checkpoint_and_pruning(tmp_path):
    assert rundir.latest_checkpoint(tmp_path) is None
    d = rundir.checkpoint_dir(tmp_path)
    state = {
        "model": {},
        "scene": {},
    }  # what every checkpoint must hold besides its step (rundir.CHECKPOINT_KEYS)
    for step in (3, 6, 9):
        rundir.write_checkpoint(d / rundir.periodic_checkpoint_name(step), {**state, "step": step})
    rundir.write_checkpoint(
        d / rundir.timed_checkpoint_name(60.0), {**state, "step": 10}
    )  # not a resume point
    assert rundir.latest_checkpoint(tmp_path).name == "step_0000009.pt"
    rundir.write_checkpoint(d / rundir.FINAL, {**state, "step": 12})
    assert rundir.latest_checkpoint(tmp_path).name == "final.pt"
    rundir.prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in d.glob("*.pt")) == [
        "final.pt",
        "step_0000006.pt",
        "step_0000009.pt",
        "time_00060.0s.pt",
    ]


def test_metrics_append_and_truncate(tmp_path):
    for step in (1, 2, 3):
        rundir.append_metrics(tmp_path, {"step": step, "loss": 1.0 / step})
    rundir.append_metrics(tmp_path, {"step": 3, "val_psnr": 20.0})
    rundir.truncate_metrics(tmp_path, 2)
    lines = [json.loads(ln) for ln in rundir.metrics_path(tmp_path).read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2]
    rundir.clear_metrics(tmp_path)
    assert not rundir.metrics_path(tmp_path).exists()


def test_a_half_written_metrics_line_is_dropped_on_resume(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss": 0.5}\n{"step": 2, "loss": 0.4}\n{"step": 3, "lo'
    )
    rundir.truncate_metrics(tmp_path, 2)
    assert (
        tmp_path / "metrics.jsonl"
    ).read_text() == '{"step": 1, "loss": 0.5}\n{"step": 2, "loss": 0.4}\n'


@pytest.mark.parametrize("name, text", [("config.json", "{not json"), ("meta.json", "[1, 2]")])
def test_damaged_run_files_are_run_dir_errors_that_name_them(tmp_path, name, text):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / name).write_text(text)
    with pytest.raises(rundir.RunDirError, match=f"{name}: damaged"):
        rundir.read_config(tmp_path) if name == "config.json" else rundir.read_meta(tmp_path)
