"""write_json_atomic writes strict JSON: non-finite floats become null, and the record says why."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.core.fsutil import finite_json, write_json_atomic
from pipeline.eval import report
from pipeline.orchestrate import runner as run


def strict_load(path):
    def refuse(const):
        raise ValueError(f"non-standard JSON constant {const}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.mark.parametrize(
    "obj, clean, notes",
    [
        (
            {"a": 1.5, "b": "x", "c": None, "d": True},
            {"a": 1.5, "b": "x", "c": None, "d": True},
            [],
        ),
        (
            {"metrics": {"psnr": math.nan, "ssim": 0.9}},
            {"metrics": {"psnr": None, "ssim": 0.9}},
            ["metrics.psnr: nan"],
        ),
        ({"v": [1.0, math.inf, -math.inf]}, {"v": [1.0, None, None]}, ["v[1]: inf", "v[2]: -inf"]),
        (
            {"views": [{"psnr": 20.0}, {"psnr": math.nan}]},
            {"views": [{"psnr": 20.0}, {"psnr": None}]},
            ["views[1].psnr: nan"],
        ),
        (
            {"s": np.float32("nan"), "t": np.float64(2.5), "i": np.int64(3), "b": np.bool_(True)},
            {"s": None, "t": 2.5, "i": 3, "b": True},
            ["s: nan"],
        ),
        (
            {"a": np.array([[1.0, np.nan], [np.inf, 2.0]])},
            {"a": [[1.0, None], [None, 2.0]]},
            ["a[0][1]: nan", "a[1][0]: inf"],
        ),
        ((1.0, math.nan), [1.0, None], ["[1]: nan"]),
        (math.nan, None, ["$: nan"]),
        ({3: -math.inf}, {3: None}, ["3: -inf"]),
    ],
)
def test_finite_json(obj, clean, notes):
    got, got_notes = finite_json(obj)
    assert got == clean and got_notes == notes
    assert all(
        type(a) is type(b) for a, b in zip(_leaves(got), _leaves(clean))
    )  # numpy scalars became Python ones


def _leaves(o):
    if isinstance(o, dict):
        return [x for v in o.values() for x in _leaves(v)]
    if isinstance(o, list):
        return [x for v in o for x in _leaves(v)]
    return [o]


def test_finite_json_leaves_its_input_alone():
    obj = {"a": [math.nan]}
    finite_json(obj)
    assert math.isnan(obj["a"][0])


def test_write_json_atomic_writes_null_and_records_why(tmp_path):
    path = tmp_path / "metrics.json"
    write_json_atomic(
        path,
        {"summary": {"psnr": float("nan"), "ssim": np.float32(0.5)}, "depth": np.array([np.inf])},
    )
    got = strict_load(path)
    assert got["summary"] == {"psnr": None, "ssim": 0.5} and got["depth"] == [None]
    assert got["non_finite"] == ["summary.psnr: nan", "depth[0]: inf"]
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()


def test_write_json_atomic_keeps_finite_records_as_they_were(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"psnr": 30.0})
    assert (tmp_path / "a.json").read_text() == '{\n  "psnr": 30.0\n}\n'


def test_a_list_record_gets_null_but_no_key(tmp_path):
    write_json_atomic(tmp_path / "summary.json", [{"psnr": math.nan}])
    assert strict_load(tmp_path / "summary.json") == [{"psnr": None}]


def test_earlier_notes_are_kept(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"non_finite": ["x: nan"], "y": math.inf})
    assert strict_load(tmp_path / "a.json")["non_finite"] == ["x: nan", "y: inf"]


def test_an_unserialisable_value_still_fails_and_leaves_nothing(tmp_path):
    with pytest.raises(TypeError, match="cannot serialise object"):
        write_json_atomic(tmp_path / "a.json", {"x": object()})
    assert list(tmp_path.iterdir()) == []


def test_the_report_shows_null_metrics_as_a_dash():
    m = {
        "preset": "fast",
        "run_dir": "/r",
        "train_seconds": None,
        "steps": 1,
        "summary": {
            "psnr": None,
            "ssim": None,
            "n_views": 1,
            "image_size": [8, 8],
            "render_s_median": None,
        },
        "views": [
            {"name": "v.png", "psnr": None, "ssim": None, "render_s": None, "image": "views/v.png"}
        ],
        "protocol": {},
        "stages": {},
        "machine": {},
    }
    page = report.report_html(m, has_plot=False)
    assert (
        "Test PSNR <b>&mdash; dB</b>, SSIM <b>&mdash;</b>" in page and "v.png: &mdash; dB" in page
    )


def test_summarize_reads_null_metrics_as_missing(tmp_path):
    ev = tmp_path / "scene" / "eval-fast-true"
    write_json_atomic(
        ev / "metrics.json",
        {"preset": "fast", "summary": {"psnr": math.nan, "ssim": 0.5, "render_s_median": math.inf}},
    )
    rows = run.summarize(tmp_path)
    assert rows[0]["psnr"] is None and rows[0]["ssim"] == 0.5 and rows[0]["render_s"] is None
    assert strict_load(tmp_path / "summary.json")[0]["psnr"] is None
