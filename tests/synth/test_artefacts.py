"""Capture artefacts (synth.artefacts): drift within its bounds and reproducible, noise with the
Poisson-Gaussian variance it claims, nothing changed when every artefact is off."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.core import imageio
from synth.artefacts import CaptureError, CaptureSpec, apply_capture, captures_json, view_captures
from synth.dataset import RenderConfig, prepare, synthesize


def test_no_artefact_leaves_the_image_as_it_is():
    spec = CaptureSpec()
    assert not spec.active
    img = np.random.default_rng(0).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    (v,) = view_captures(spec, 1, seed=3)
    assert v.exposure_gain == 1.0 and v.white_balance == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(apply_capture(img, v), img)


def test_drift_stays_in_its_bounds_is_reproducible_and_varies_between_views():
    spec = CaptureSpec(exposure_stops=0.4, white_balance=0.04)
    views = view_captures(spec, 200, seed=7)
    assert views == view_captures(spec, 200, seed=7)  # the same seed, the same drift
    assert views != view_captures(spec, 200, seed=8)
    stops = np.log2([v.exposure_gain for v in views])
    assert np.all(np.abs(stops) <= 0.4) and stops.max() - stops.min() > 0.6  # spread over the range
    wb = np.array([v.white_balance for v in views])
    assert np.all(np.abs(wb - 1) <= 0.04) and np.all(wb[:, 1] == 1.0)  # green is the reference
    img = np.full((4, 4, 3), 0.25, np.float32)
    out = apply_capture(img, views[0])
    np.testing.assert_allclose(
        out[0, 0], 0.25 * views[0].colour_gain, rtol=1e-6
    )  # exactly the recorded gain


def test_noise_has_the_poisson_gaussian_variance():
    spec = CaptureSpec(noise_shot=1e-3, noise_read=5e-3)
    (v,) = view_captures(spec, 1, seed=1)
    for level in (0.1, 0.5):
        img = np.full((256, 256, 3), level, np.float32)
        out = apply_capture(img, v).astype(np.float64)
        want = 1e-3 * level + 5e-3**2
        assert abs(out.var() / want - 1) < 0.05  # 196k samples: the variance to within 5 %
        assert abs(out.mean() - level) < 1e-3
    dark = apply_capture(np.zeros((64, 64, 3), np.float32), v)
    assert dark.min() >= 0.0  # no negative light


@pytest.mark.parametrize(
    "bad",
    [
        dict(exposure_stops=-1),
        dict(white_balance=1.0),
        dict(noise_read=float("nan")),
        dict(exposure_stops=5),
    ],
)
def test_impossible_settings_are_refused_by_name(bad):
    with pytest.raises(CaptureError, match=f"capture.{next(iter(bad))}"):
        view_captures(CaptureSpec(**bad), 2, seed=0)


def test_the_truth_is_json_ready():
    views = view_captures(CaptureSpec(exposure_stops=0.3), 3, seed=0)
    d = captures_json(views)
    assert len(d) == 3 and set(d[0]) == {
        "exposure_gain",
        "white_balance",
        "noise_shot",
        "noise_read",
        "seed",
        "motion_px",
        "motion_dir",
    }
    assert all(isinstance(x["exposure_gain"], float) for x in d)


def test_a_drifting_capture_records_its_truth_and_keeps_the_clean_radiance(tmp_path):
    clean_cfg = RenderConfig(res=24, views=3, spp=4, seed=2)
    drift_cfg = RenderConfig(
        res=24, views=3, spp=4, seed=2, capture=CaptureSpec(exposure_stops=0.5, white_balance=0.05)
    )
    assert prepare("default", clean_cfg).fingerprint != prepare("default", drift_cfg).fingerprint
    synthesize("default", tmp_path / "clean", clean_cfg)
    synthesize("default", tmp_path / "drift", drift_cfg)
    meta = json.loads((tmp_path / "drift" / "meta.json").read_text())
    assert json.loads((tmp_path / "clean" / "meta.json").read_text())["capture"] is None
    truth = meta["capture"]["views"]
    assert len(truth) == 3
    for k, v in enumerate(truth):
        name = f"r_{k:03d}"
        exr_c = imageio.read_exr(tmp_path / "clean" / "exr" / f"{name}.exr")
        exr_d = imageio.read_exr(tmp_path / "drift" / "exr" / f"{name}.exr")
        np.testing.assert_array_equal(exr_c["R"], exr_d["R"])  # the truth stays the clean radiance
        a = imageio.read_image(tmp_path / "clean" / "images" / f"{name}.png")
        b = imageio.read_image(tmp_path / "drift" / "images" / f"{name}.png")
        lin_a, lin_b = imageio.linear_from_srgb(a[..., :3]), imageio.linear_from_srgb(b[..., :3])
        covered = (
            (a[..., 3] > 0.99) & (lin_a.max(-1) < 0.5) & (lin_a.min(-1) > 0.02)
        )  # opaque, unclipped
        gain = np.asarray(v["exposure_gain"]) * np.asarray(v["white_balance"])
        ratio = np.median(lin_b[covered] / lin_a[covered], axis=0)
        np.testing.assert_allclose(
            ratio, gain, rtol=0.03
        )  # the recorded colour gain, through 8-bit sRGB


def test_a_phone_like_folder_of_jpegs(tmp_path):
    cfg = RenderConfig(
        res=32,
        views=3,
        spp=4,
        seed=1,
        layout="images",
        jpeg_quality=85,
        capture=CaptureSpec(exposure_stops=0.3, noise_shot=1e-4),
    )
    synthesize("default", tmp_path / "jpg", cfg)
    synthesize(
        "default",
        tmp_path / "png",
        RenderConfig(
            res=32,
            views=3,
            spp=4,
            seed=1,
            layout="images",
            capture=CaptureSpec(exposure_stops=0.3, noise_shot=1e-4),
        ),
    )
    jpgs = sorted((tmp_path / "jpg" / "images").iterdir())
    assert [p.suffix for p in jpgs] == [".jpg"] * 3
    for j in jpgs:
        a = imageio.read_image(j)
        b = imageio.read_image(tmp_path / "png" / "images" / f"{j.stem}.png")
        assert a.shape == b.shape and 0 < np.abs(a - b).mean() < 0.03  # lossy, but the same picture
    with pytest.raises(Exception, match="jpeg_quality applies to the images layout"):
        prepare("default", RenderConfig(res=16, views=2, layout="blender", jpeg_quality=90))
    with pytest.raises(Exception, match="jpeg_quality must be 1..100"):
        prepare("default", RenderConfig(res=16, views=2, layout="images", jpeg_quality=0))
