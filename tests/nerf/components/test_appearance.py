"""Per-image appearance: the transforms, the data test, the decisions,
training and resume with them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nerf import config as C
from nerf.adaptive import rules as adaptive
from nerf.components.appearance import AppearanceTransforms, neighbour_colour_disagreement
from nerf.data.loader import SceneData, Views
from nerf.trainer import train
from nerf.types import SceneBox
from pipeline.core.conventions import Pinhole, look_at_opengl
from tests.helpers import SMALL_FAST, Killed, kill_at


def test_transforms_start_at_identity_and_apply_the_affine_map():
    a = AppearanceTransforms(3)
    rgb = torch.rand(10, 3)
    ids = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1, 2, 0])
    assert torch.equal(a(rgb, ids), rgb) and float(a.regulariser().detach()) == 0.0
    with (
        torch.no_grad()
    ):  # image 1 gains 1.5, 1, 0.75 and a red offset; image 2 the opposite: the mean is identity
        a.delta[1] = torch.diag(torch.tensor([0.5, 0.0, -0.25]))
        a.delta[2] = -a.delta[1]
        a.bias[1] = torch.tensor([0.1, 0.0, 0.0])
        a.bias[2] = -a.bias[1]
    out = a(rgb, ids)
    torch.testing.assert_close(
        out[1], rgb[1] * torch.tensor([1.5, 1.0, 0.75]) + torch.tensor([0.1, 0.0, 0.0])
    )
    torch.testing.assert_close(
        out[2], rgb[2] * torch.tensor([0.5, 1.0, 1.25]) - torch.tensor([0.1, 0.0, 0.0])
    )
    torch.testing.assert_close(out[0], rgb[0])
    assert float(a.regulariser().detach()) == pytest.approx(2 * (0.25 + 0.0625 + 0.01) / 3)
    with (
        torch.no_grad()
    ):  # a shift shared by every image is no transform at all (the gauge is the field's)
        a.delta += 0.3
        a.bias += 0.2
    torch.testing.assert_close(a(rgb, ids), out)


def _ring(n=12, h=8):
    """``n`` cameras on a ring looking at the origin
    and images of one smooth colour field seen by each."""
    poses = np.stack(
        [
            look_at_opengl(
                np.array([3 * np.cos(a), 3 * np.sin(a), 1.0]), np.zeros(3), np.array([0, 0, 1.0])
            )
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)
        ]
    )
    base = (
        np.array([0.4, 0.3, 0.2])
        * (1 + 0.05 * np.sin(np.linspace(0, 2 * np.pi, n, endpoint=False)))[:, None]
    )
    return poses, np.broadcast_to(base[:, None, None, :], (n, h, h, 3)).astype(np.float32).copy()


def test_neighbour_disagreement_sees_gains_and_white_balance_but_not_consistent_views():
    poses, images = _ring()
    clean = neighbour_colour_disagreement(images, poses)
    assert (
        clean.luminance < 0.05
        and clean.chroma < 1e-6
        and clean.nearest_deg == pytest.approx(28.4, abs=0.5)
    )
    gains = 2.0 ** np.array(
        [0.4, -0.4] * 6
    )  # alternate +-0.4 stops: every pair of neighbours differs
    lum = neighbour_colour_disagreement(
        images * gains[:, None, None, None].astype(np.float32), poses
    )
    assert lum.luminance == pytest.approx(0.8 * np.log(2), abs=0.06) and lum.chroma < 1e-6
    wb = np.array([[1.05, 1.0, 0.95], [0.95, 1.0, 1.05]] * 6, np.float32)
    chroma = neighbour_colour_disagreement(images * wb[:, None, None, :], poses)
    assert chroma.chroma > adaptive.APPEARANCE_CHROMA


def _scene(alphas: np.ndarray | None, meta: dict, images=None) -> SceneData:
    poses, imgs = _ring()
    images = imgs if images is None else images
    cams = [Pinhole(8.0, 8.0, 4.0, 4.0, 8, 8)] * len(poses)
    v = Views([f"v{i}" for i in range(len(poses))], images, alphas, poses, cams)
    return SceneData(
        None,
        "nerfstudio",
        {"train": v},
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        (0.0, 0.0, 0.0),
        alphas is not None,
        "x",
        meta,
    )


def _silhouettes(n=12, h=8):
    a = np.zeros((n, h, h), np.float32)
    a[:, 2:6, 2:6] = 1.0
    return a


FAST = C.get_preset("fast")


def test_contraction_is_on_for_a_real_background_and_off_for_an_object_against_transparency():
    on, why = adaptive.contraction(FAST, _scene(None, {}))
    assert on and "background is real" in why
    off, why = adaptive.contraction(FAST, _scene(_silhouettes(), {}))
    assert not off and "transparency" in why
    assert (
        adaptive.contraction(C.replace(FAST, sampling={"contraction": "off"}), _scene(None, {}))[0]
        is False
    )
    assert adaptive.contraction(C.get_preset("paper-small"), _scene(None, {}))[0] is False


def test_the_distortion_loss_follows_the_contraction_unless_the_configuration_says():
    on, why = adaptive.distortion(FAST, contracted=True)
    assert on and "unbounded" in why
    solid = np.zeros((4, 16, 16, 1), np.float32)
    solid[:, 4:12, 4:12] = 1.0
    solid[:, 4, 4:12] = 0.5  # an anti-aliased rim
    on, why = adaptive.distortion(FAST, contracted=False, alphas=solid)
    assert on and "opaque surfaces" in why
    smoke = np.where(solid > 0, 0.3, 0.0).astype(
        np.float32
    )  # partly transparent everywhere it covers
    on, why = adaptive.distortion(FAST, contracted=False, alphas=smoke)
    assert not on and "volumetric" in why
    assert (
        adaptive.soft_alpha_fraction(solid) == 8 / 64 and adaptive.soft_alpha_fraction(None) == 0.0
    )
    assert (
        adaptive.distortion(C.replace(FAST, sampling={"distortion": "off"}), contracted=True)[0]
        is False
    )
    assert (
        adaptive.distortion(C.replace(FAST, sampling={"distortion": "on"}), contracted=False)[0]
        is True
    )


def test_appearance_decisions():
    synth = {"stage": "synth", "config": {"capture": {"exposure_stops": 0.0, "white_balance": 0.0}}}
    assert adaptive.appearance(FAST, _scene(_silhouettes(), synth))[0] is False
    drift = {"stage": "synth", "config": {"capture": {"exposure_stops": 0.4, "white_balance": 0.0}}}
    assert adaptive.appearance(FAST, _scene(None, drift))[0] is True
    assert (
        adaptive.appearance(FAST, _scene(_silhouettes(), {}))[0] is False
    )  # transparent, no record
    assert (
        adaptive.appearance(FAST, _scene(None, {}))[0] is False
    )  # consistent views from elsewhere
    _, images = _ring()
    gains = (2.0 ** np.array([0.4, -0.4] * 6))[:, None, None, None].astype(np.float32)
    on, why = adaptive.appearance(FAST, _scene(None, {}, images * gains))
    assert on and "log luminance" in why
    assert (
        adaptive.appearance(C.replace(FAST, data={"appearance": "off"}), _scene(None, drift))[0]
        is False
    )


def test_a_transparent_object_scene_decides_contraction_and_appearance_off(default_tiny, tmp_path):
    train(C.replace(SMALL_FAST, train={"iters": 2}), default_tiny, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    dec = {d["name"]: d for d in meta["decisions"]}
    assert dec["contraction"]["value"] is False and dec["appearance"]["value"] is False
    assert dec["distortion_loss"]["value"] is True  # opaque surfaces: thinned
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["sampling"]["contraction"] == "off" and saved["data"]["appearance"] == "off"
    assert saved["sampling"]["distortion"] == "on"
    assert "appearance" not in torch.load(
        tmp_path / "run" / "checkpoints" / "final.pt", weights_only=False
    )


@pytest.mark.parametrize("contraction", ["off", "on"])
def test_appearance_and_contraction_runs_resume_bit_for_bit(default_tiny, tmp_path, contraction):
    cfg = C.replace(SMALL_FAST, data={"appearance": "on"}, sampling={"contraction": contraction})
    full = train(cfg, default_tiny, tmp_path / "full")
    with pytest.raises(Killed):
        train(cfg, default_tiny, tmp_path / "resumed", progress=kill_at(6))
    resumed = train(cfg, default_tiny, tmp_path / "resumed", resume=True)
    a = torch.load(tmp_path / "full" / "checkpoints" / "final.pt", weights_only=False)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "final.pt", weights_only=False)
    for part in ("model", "appearance"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    assert resumed.final_loss == full.final_loss
    assert float(a["appearance"]["delta"].abs().max()) > 0  # the transforms were trained
    meta = json.loads((tmp_path / "full" / "meta.json").read_text())
    refit = next(d for d in meta["decisions"] if d["name"] == "box_refit")
    if contraction == "on":
        assert not refit["value"] and "contracted" in refit["reason"]
