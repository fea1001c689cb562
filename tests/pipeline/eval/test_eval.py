"""The eval stage and the pipeline runner on tiny code-made runs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

import pipeline.eval.score
from pipeline.commands.main import main as nerflab_main
from pipeline.core.imageio import linear_from_srgb, read_image, srgb_from_linear
from pipeline.eval.evaluation import EvalError, run_eval
from pipeline.orchestrate import runner as R
from tests.helpers import TINY_FAST

HALF_STEP = 0.5 / 255  # the largest rounding error of an 8-bit PNG


def truth_srgb(ds: Path, name: str) -> np.ndarray:
    """``[h, w, 3]`` the protocol's truth straight from the dataset's PNG: c a + (1 - a) bg in
    linear space, bg white (``background: auto`` behind RGBA images), then sRGB-encoded."""
    rgba = read_image(ds / name)
    a = rgba[..., 3:4]
    return srgb_from_linear(linear_from_srgb(rgba[..., :3]) * a + (1.0 - a))


def panels(png: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``views/NAME.png`` cut into its prediction, truth and error-map panels."""
    img = read_image(png)[..., :3].astype(np.float64)
    w = img.shape[1] // 3
    return img[:, :w], img[:, w : 2 * w], img[:, 2 * w :]


def test_eval_writes_metrics_views_and_report(tiny_run, tiny_sphere, tmp_path):
    out = tmp_path / "eval"
    m = run_eval(tiny_run, out)
    j = json.loads((out / "metrics.json").read_text())
    test_names = json.loads((tiny_sphere / "transforms.json").read_text())["test_filenames"]
    assert [v["name"] for v in j["views"]] == test_names == j["protocol"]["frames"]
    assert j["summary"]["n_views"] == len(test_names)
    for v in j["views"]:
        assert v["image"] == f"views/{Path(v['name']).stem}.png"
        pred, truth, error = panels(out / v["image"])
        # The truth panel is the dataset's image composited and encoded as the protocol says.
        np.testing.assert_allclose(truth, truth_srgb(tiny_sphere, v["name"]), atol=HALF_STEP + 1e-6)
        # The reported PSNR and SSIM are those of the written prediction against that truth (up to
        # the PNG's 8-bit rounding, which moves them by far less than the tolerances).
        assert v["psnr"] == pytest.approx(-10 * np.log10(np.mean((pred - truth) ** 2)), abs=0.02)
        assert v["ssim"] == pytest.approx(
            structural_similarity(
                pred,
                truth,
                channel_axis=-1,
                data_range=1.0,
                gaussian_weights=True,
                sigma=1.5,
                use_sample_covariance=False,
            ),
            abs=2e-3,
        )
        # The third panel maps e = 4 x the mean absolute difference to red = min(1.5 e, 1). From the
        # rounded panels e is off by at most 4 x 2 half steps,
        # red by 1.5 x that plus its own rounding.
        e = np.clip(4 * np.abs(pred - truth).mean(-1), 0, 1)
        np.testing.assert_allclose(
            error[..., 0], np.clip(1.5 * e, 0, 1), atol=1.5 * 4 * 2 * HALF_STEP + HALF_STEP
        )
    s = j["summary"]
    for key in ("psnr", "ssim", "depth_abs_rel", "depth_rmse", "mask_iou"):
        assert s[key] == pytest.approx(np.mean([v[key] for v in j["views"]]), rel=1e-12), key
    assert s["lpips"] is None and "absent" in j["protocol"]["lpips"]
    assert s["image_size"] == [32, 32] and s["checkpoint_step"] == TINY_FAST.train.iters
    assert j["protocol"]["colour_space"].startswith("sRGB")
    assert "synth" in j["stages"] and j["stages"]["train"]["preset"] == "tiny-fast"
    page = (out / "index.html").read_text()
    assert "Test PSNR" in page and "views/" in page and "<script" not in page
    assert m["model_size"]["n_params"] > 0


def test_eval_metrics_of_a_known_prediction_are_the_closed_forms(
    tiny_run, tiny_sphere, tmp_path, monkeypatch
):
    """A "model" that renders the exact truth, the true silhouette and 1.25 x the true depth."""
    t = json.loads((tiny_sphere / "transforms.json").read_text())
    frames = [f for f in t["frames"] if f["file_path"] in t["test_filenames"]]

    def known_render(model, pose, cam, chunk, autocast=None):
        f = next(f for f in frames if np.allclose(f["transform_matrix"], pose))
        z_true = np.load(tiny_sphere / f["depth_npy_path"])
        i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5, indexing="xy")
        ray_length_per_z = np.sqrt(
            ((i - cam.cx) / cam.fl_x) ** 2 + ((j - cam.cy) / cam.fl_y) ** 2 + 1
        )
        return {
            "rgb": torch.from_numpy(linear_from_srgb(truth_srgb(tiny_sphere, f["file_path"]))),
            "opacity": torch.from_numpy((z_true > 0).astype(np.float32)),
            "depth": torch.from_numpy(1.25 * z_true * ray_length_per_z),
        }

    monkeypatch.setattr(pipeline.eval.score, "render_view", known_render)
    m = run_eval(tiny_run, tmp_path / "eval")
    assert len(m["views"]) == len(frames)
    for v, f in zip(m["views"], frames):
        z_true = np.load(tiny_sphere / f["depth_npy_path"])
        surface = z_true[z_true > 0]
        assert v["psnr"] == 100.0  # MSE 0: the cap
        assert v["ssim"] == pytest.approx(1.0, abs=1e-12)
        assert v["mask_iou"] == 1.0
        assert v["depth_abs_rel"] == pytest.approx(0.25, rel=1e-5)  # |1.25 z - z| / z
        assert v["depth_rmse"] == pytest.approx(0.25 * np.sqrt(np.mean(surface**2)), rel=1e-5)
        assert v["depth_n_pixels"] == surface.size
    assert m["summary"]["psnr"] == 100.0 and m["summary"]["depth_abs_rel"] == pytest.approx(
        0.25, rel=1e-5
    )


def test_eval_refuses_incomplete_or_missing_runs(tiny_run, tmp_path):
    with pytest.raises(EvalError, match="not a nerflab run"):
        run_eval(tmp_path, tmp_path / "e1")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken)
    meta = json.loads((broken / "meta.json").read_text())
    meta["complete"] = False
    (broken / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(EvalError, match="incomplete .*resume it"):
        run_eval(broken, tmp_path / "e2")
    shutil.rmtree(broken / "checkpoints")  # killed -9 before its first checkpoint
    with pytest.raises(
        EvalError, match="before its first checkpoint, so there is nothing to resume"
    ):
        run_eval(broken, tmp_path / "e3")
    assert not any((tmp_path / e).exists() for e in ("e1", "e2", "e3"))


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


def headless_chromium(chromium: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    """``chromium --headless`` with no sandbox, GPU or background networking, its profile in
    ``profile``, ``args`` after those; output captured, 2 minutes at the most."""
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
    return subprocess.run(
        [chromium, *flags, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_report_renders_in_headless_chromium(tiny_run, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium not installed")
    out = tmp_path / "eval"
    run_eval(tiny_run, out)
    shot = tmp_path / "shot.png"
    page = (out / "index.html").as_uri()
    quiet = ["--disable-component-update", "--disable-sync", "--no-first-run"]
    screenshot = [f"--screenshot={shot}", "--window-size=1200,900"]
    r = headless_chromium(chromium, tmp_path / "ud", *quiet, *screenshot, page)
    assert shot.is_file() and shot.stat().st_size > 10_000, r.stderr[-2000:]
    dom = headless_chromium(chromium, tmp_path / "ud2", "--dump-dom", page).stdout
    assert 'id="summary"' in dom and "Test PSNR" in dom


def test_pipeline_runner_skips_up_to_date_steps(tmp_path, monkeypatch):
    calls = []

    def fake_call(cmd):
        calls.append(cmd[3])
        step = cmd[3]
        d = R.step_dirs(tmp_path, "fast", "true")
        made = {  # a complete run: its final.pt and a meta.json that says so
            "synth": {d["data"] / "meta.json": "{}"},
            "train": {
                d["run"] / "checkpoints" / "final.pt": "",
                d["run"] / "meta.json": '{"complete": true}',
            },
            "eval": {d["eval"] / "metrics.json": "{}"},
        }[step]
        for path, text in made.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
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


def _metrics(root: Path, run: str, psnr: float) -> None:
    pose = {"truth": {"rotation_error_deg": {"mean": 0.2}}}
    m = {
        "summary": {"psnr": psnr, "ssim": 0.9, "depth_abs_rel": None, "render_s_median": 0.5},
        "preset": "fast",
        "train_seconds": 12.34,
        "stages": {"synth": {"scene": run}, "pose": pose},
    }
    (root / run / "eval-fast-colmap").mkdir(parents=True)
    (root / run / "eval-fast-colmap" / "metrics.json").write_text(json.dumps(m))


def test_summarize_subcommand_writes_one_table(tmp_path, capsys):
    _metrics(tmp_path, "default", 28.123456)
    _metrics(tmp_path, "glossy", 24.5)
    assert nerflab_main(["summarize", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["run"], r["scene"], r["poses"], r["psnr"], r["pose_rot_err_deg"]) for r in rows] == [
        ("default", "default", "colmap", 28.123, 0.2),
        ("glossy", "glossy", "colmap", 24.5, 0.2),
    ]
    assert [r["chamfer_l1"] for r in rows] == [
        None,
        None,
    ]  # no geometry scored: the columns are there, empty
    assert capsys.readouterr().out.startswith("| run | scene | preset | poses | psnr |")
    assert (
        (tmp_path / "summary.csv")
        .read_text()
        .splitlines()[0]
        .startswith("run,scene,preset,poses,psnr")
    )
    out = tmp_path / "elsewhere"
    assert nerflab_main(["summarize", str(tmp_path), str(out)]) == 0
    assert json.loads((out / "summary.json").read_text()) == rows
    (tmp_path / "empty").mkdir()
    assert nerflab_main(["summarize", str(tmp_path / "empty")]) == 1  # no run found


def test_summarize_as_a_subprocess(tmp_path):
    _metrics(tmp_path, "default", 28.0)
    r = subprocess.run(
        [sys.executable, "-m", "pipeline.commands", "summarize", str(tmp_path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "| default | default | fast | colmap | 28.0 |" in r.stdout


def test_run_runs_the_pipeline(tmp_path, monkeypatch):
    calls = []
    import pipeline.commands.run as run_cmd

    monkeypatch.setattr(run_cmd, "run_pipeline", lambda *a: calls.append(a) or 0)
    assert (
        nerflab_main(
            ["run", "--scene", "glossy", "--poses", "true", "--out", str(tmp_path), "--res", "64"]
        )
        == 0
    )
    assert calls == [
        ("glossy", "fast", "true", str(tmp_path), 64, None, 64, 0, (), (), False)
    ]  # run_pipeline picks the views


def test_affine_colour_protocols_of_an_exact_affine_transform_are_the_closed_forms():
    """An image that is an exact affine colour map of the render:
    both appearance PSNRs are the cap."""
    g = np.random.default_rng(0)
    pred = g.uniform(0.0, 1.0, (16, 20, 3))
    m = np.array([[0.7, 0.1, 0.0], [0.0, 0.8, 0.1], [0.1, 0.0, 0.7]])
    truth = pred @ m + np.array([0.05, 0.05, 0.1])  # in [0, 1]: the clip changes nothing
    x = pipeline.eval.score.fit_affine_colour(pred, truth)
    np.testing.assert_allclose(x, np.vstack([m, [0.05, 0.05, 0.1]]), atol=1e-10)
    assert pipeline.eval.score.psnr_affine(pred, truth) == 100.0
    assert pipeline.eval.score.psnr_left_right(pred, truth) == 100.0
    raw = -10 * np.log10(np.mean((pred - truth) ** 2))
    assert raw < 30
    # The left/right protocol only sees the left half:
    # a map that differs on the right is not fitted.
    other = truth.copy()
    other[:, 10:] = pred[:, 10:] * 0.5
    assert pipeline.eval.score.psnr_left_right(pred, other) < 30


def test_eval_reports_the_appearance_protocols_beside_the_raw_psnr(
    tiny_run, tiny_sphere, tmp_path, monkeypatch
):
    t = json.loads((tiny_sphere / "transforms.json").read_text())
    frames = [f for f in t["frames"] if f["file_path"] in t["test_filenames"]]
    m = np.array([[0.7, 0.1, 0.0], [0.0, 0.8, 0.1], [0.1, 0.0, 0.7]])

    def affine_render(
        model, pose, cam, chunk, autocast=None
    ):  # a render whose colour is an affine map of the truth
        f = next(f for f in frames if np.allclose(f["transform_matrix"], pose))
        srgb = truth_srgb(tiny_sphere, f["file_path"]) @ m + np.array([0.05, 0.05, 0.1])
        return {
            "rgb": torch.from_numpy(linear_from_srgb(srgb).astype(np.float32)),
            "opacity": torch.ones(cam.h, cam.w),
            "depth": torch.ones(cam.h, cam.w),
        }

    monkeypatch.setattr(pipeline.eval.score, "render_view", affine_render)
    out = tmp_path / "eval"
    res = run_eval(tiny_run, out)
    for v in res["views"]:
        assert v["psnr_affine"] > 60 and v["psnr_lr"] > 60 and v["psnr"] < 35
    j = json.loads((out / "metrics.json").read_text())
    s = j["summary"]
    for key in ("psnr_affine", "psnr_lr"):
        assert s[key] == pytest.approx(np.mean([v[key] for v in j["views"]]), rel=1e-12)
        assert key in j["protocol"]
    page = (out / "index.html").read_text()
    assert "PSNR affine" in page and "PSNR left/right" in page and f"{s['psnr_lr']:.2f}" in page


def test_recovered_cameras_are_never_mapped_twice(tmp_path):
    """A pose dataset scored against itself (no truth beside it, or named with --data) renders its
    own recovered cameras; only a truth dataset's cameras go through the pose stage's Sim(3)."""
    from pipeline.core.sim3 import Sim3
    from pipeline.eval.evaluation import TruthSource, truth_source

    sim = Sim3(2.0, np.eye(3), np.zeros(3)).to_dict()
    pose_dir, synth_dir = tmp_path / "pose", tmp_path / "truth"

    def stages(synth):
        return {
            "_pose_dataset": {"sim3_recon_from_true": sim},
            "_synth_dir": synth,
            "pose": {"data_dir": str(pose_dir)},
        }

    assert truth_source(stages(None), None) == TruthSource(
        None, None
    )  # a bare folder without truth: its own views
    assert (
        truth_source(stages(None), pose_dir).pose_map is None
    )  # told to score on the pose dataset
    mapped = truth_source(stages(str(synth_dir)), None)
    assert (
        mapped.data_dir == synth_dir and mapped.pose_map.scale == 2.0
    )  # the truth's cameras, mapped


def test_what_could_not_be_scored_is_said():
    from pipeline.eval.evaluation import unscored
    from pipeline.eval.report import unscored_items

    capture = unscored(
        {"depth_abs_rel": None, "mask_iou": None, "lpips": None},
        {"pose": {"truth": None}},
        "absent: no LPIPS weights supplied",
    )
    assert [u["what"] for u in capture] == ["depth error", "mask IoU", "pose error", "LPIPS"]
    assert "confidence" in capture[2]["why"]
    synth = unscored(
        {"depth_abs_rel": 0.01, "mask_iou": 0.9, "lpips": 0.1},
        {"pose": {"truth": {"n_correct": 40}}},
        "",
    )
    assert synth == []
    page = unscored_items({"not_scored": capture})
    assert "id='not-scored'" in page and "pose error" in page
    assert unscored_items({}) == ""  # records written before the list
