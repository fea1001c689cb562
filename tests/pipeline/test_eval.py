"""The eval stage and the pipeline runner on tiny code-made runs."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from nerf import config as C
from nerf.trainer import train
from pipeline.eval import EvalError, run_eval

TINY = C.replace(C.get_preset("fast"), preset="tiny-fast",
                 field={"levels": 4, "log2_table_size": 12, "finest_resolution": 64, "hidden_width": 16},
                 sampling={"march_steps": 64, "occupancy_resolution": 16},
                 train={"iters": 20, "batch_rays": 256, "val_every": 0, "ckpt_every": 10})


@pytest.fixture(scope="module")
def tiny_run(tiny_sphere, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "run"
    train(TINY, tiny_sphere, run)
    return run


def test_eval_writes_metrics_views_and_report(tiny_run, tmp_path):
    out = tmp_path / "eval"
    m = run_eval(tiny_run, out)
    j = json.loads((out / "metrics.json").read_text())
    assert j["summary"]["n_views"] == len(j["views"]) >= 1
    for v in j["views"]:
        assert (out / v["image"]).is_file()
        assert 0 < v["psnr"] <= 100 and -1 <= v["ssim"] <= 1
        assert v["depth_abs_rel"] is None or v["depth_abs_rel"] >= 0
    assert j["summary"]["lpips"] is None and "absent" in j["protocol"]["lpips"]
    assert j["protocol"]["colour_space"].startswith("sRGB")
    assert "synth" in j["stages"] and j["stages"]["train"]["preset"] == "tiny-fast"
    page = (out / "index.html").read_text()
    assert "Test PSNR" in page and "views/" in page and "<script" not in page
    assert m["model_size"]["n_params"] > 0


def test_eval_refuses_incomplete_or_missing_runs(tiny_run, tmp_path):
    with pytest.raises(EvalError, match="not a nerflab run"):
        run_eval(tmp_path, tmp_path / "e1")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken)
    meta = json.loads((broken / "meta.json").read_text())
    meta["complete"] = False
    (broken / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(EvalError, match="incomplete"):
        run_eval(broken, tmp_path / "e2")
    assert not (tmp_path / "e1").exists() and not (tmp_path / "e2").exists()


def test_eval_keeps_an_earlier_report_when_it_fails(tiny_run, tmp_path, tiny_sphere):
    out = tmp_path / "eval"
    run_eval(tiny_run, out)
    before = (out / "metrics.json").read_text()
    empty = tmp_path / "no_test"
    shutil.copytree(tiny_sphere, empty)
    t = json.loads((empty / "transforms.json").read_text())
    t["test_filenames"] = []
    (empty / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(ValueError, match="no 'test' views"):
        run_eval(tiny_run, out, data_dir=empty)
    assert (out / "metrics.json").read_text() == before


def test_report_renders_in_headless_chromium(tiny_run, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium not installed")
    out = tmp_path / "eval"
    run_eval(tiny_run, out)
    shot = tmp_path / "shot.png"
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'ud'}",
                        f"--screenshot={shot}", "--window-size=1200,900", (out / "index.html").as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert shot.is_file() and shot.stat().st_size > 10_000, r.stderr[-2000:]
    dom = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                          f"--user-data-dir={tmp_path / 'ud2'}", "--dump-dom", (out / "index.html").as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    assert 'id="summary"' in dom and "Test PSNR" in dom


def test_pipeline_runner_skips_up_to_date_steps(tmp_path, monkeypatch):
    from pipeline import run as R

    calls = []

    def fake_call(cmd):
        calls.append(cmd[3])
        step = cmd[3]
        d = R.step_dirs(tmp_path, "fast", "true")
        marker = {"synth": d["data"] / "meta.json", "train": d["run"] / "checkpoints" / "final.pt",
                  "eval": d["eval"] / "metrics.json"}[step]
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text("{}")
        return 0

    monkeypatch.setattr(R.subprocess, "call", fake_call)
    assert R.run_pipeline("default", "fast", "true", tmp_path) == 0
    assert calls == ["synth", "train", "eval"]
    calls.clear()
    assert R.run_pipeline("default", "fast", "true", tmp_path) == 0
    assert calls == []  # everything up to date
    (tmp_path / "eval-fast-true" / "metrics.json").unlink()
    assert R.run_pipeline("default", "fast", "true", tmp_path) == 0
    assert calls == ["eval"]

    def failing(cmd):
        return 3

    (tmp_path / "eval-fast-true" / "metrics.json").unlink()
    monkeypatch.setattr(R.subprocess, "call", failing)
    assert R.run_pipeline("default", "fast", "true", tmp_path) == 3
