"""The multi-scale study's plan, rows and table, on records written by hand (no training)."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.studies.multiscale_study import VARIANTS, plan, row, table


def _write(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _fake_run(root: Path, name: str, psnrs: list[float], footprint: bool, s_per_step: float):
    d = root / name
    _write(
        d / "nerf" / "meta.json",
        {
            "preset": "fast",
            "steps": 100,
            "train_seconds": 100 * s_per_step,
            "decisions": [{"name": "footprint", "value": footprint, "reason": ""}],
        },
    )
    by_scale = [{"scale": float(2**k), "psnr": p, "ssim": 0.9} for k, p in enumerate(psnrs)]
    summary = {"psnr": psnrs[0], "ssim": 0.9}
    if len(psnrs) > 1:
        summary.update(
            by_scale=by_scale,
            psnr_scales_mean=sum(psnrs) / len(psnrs),
            ssim_scales_mean=0.9,
            flicker_ratio=1.1,
        )
    _write(d / "eval" / "metrics.json", {"summary": summary})
    return d


def test_plan_trains_on_the_variants_data_with_its_flags(tmp_path):
    ms_off = next(v for v in VARIANTS if v[0] == "ms-off")
    single_auto = next(v for v in VARIANTS if v[0] == "single-auto")
    (train, _, args), (ev, _, eargs) = plan("glossy", ms_off, tmp_path, 2.0, "fast")
    assert train == "train" and args[1] == str(tmp_path / "data-glossy-ms")
    assert args[-2:] == ["--footprint", "off"] and "--minutes" in args
    assert ev == "eval" and "--no-videos" in eargs
    args = plan("glossy", single_auto, tmp_path, 2.0, "fast")[0][2]
    assert args[1] == str(tmp_path / "data-glossy") and "--footprint" not in args


def test_rows_and_the_side_by_side_lines(tmp_path):
    rows = [
        row("s", "ms-off", _fake_run(tmp_path, "s-ms-off", [30, 31, 30, 27], False, 0.03)),
        row("s", "ms-auto", _fake_run(tmp_path, "s-ms-auto", [30.5, 32, 33, 32], True, 0.033)),
        row("s", "single-off", _fake_run(tmp_path, "s-single-off", [31.0], False, 0.03)),
        row("s", "single-auto", _fake_run(tmp_path, "s-single-auto", [31.0], False, 0.03)),
        row("s", "single-on", _fake_run(tmp_path, "s-single-on", [30.9], True, 0.036)),
    ]
    assert rows[0]["psnr_8"] == 27 and rows[0]["psnr_mean"] == 29.5
    assert rows[1]["footprint"] is True and rows[2]["psnr_mean"] == 31.0
    text = table(rows, {"res": 128, "views": 40, "spp": 64, "minutes": 2.0, "preset": "fast"})
    assert "29.50 -> 31.88 dB (+2.38), worst scale +0.50 dB" in text
    assert "step time on single-scale data, on / off: 1.20x" in text
    assert "(auto: footprint False)" in text
