"""Camera models named as COLMAP spells them, and RADIAL (k1, k2) forced by name."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.conventions import Distortion, Pinhole
from pipeline.core.errors import ConfigError
from pipeline.pose import stage
from pipeline.pose.colmap import CameraSpec, Component, SfmResult, camera_spec_from_pinhole
from pipeline.pose.config import CAMERA_MODELS, PoseConfig, camera_model_setting
from pipeline.pose.inputs import PoseInput


@pytest.mark.parametrize("name", [*CAMERA_MODELS, *(n.lower() for n in CAMERA_MODELS), " Radial "])
def test_every_colmap_name_in_either_case_is_a_setting(name):
    setting = camera_model_setting(name)
    assert setting == name.strip().lower()
    PoseConfig(camera_model=setting)  # a value the config documents


def test_an_unknown_name_is_refused_with_the_choices():
    with pytest.raises(ConfigError, match=r"'FISHEYE'.*auto, PINHOLE, SIMPLE_RADIAL, RADIAL"):
        camera_model_setting("FISHEYE")


def _component(camera: dict, error: float, n_views: int = 6) -> Component:
    names = [f"v{i}.png" for i in range(n_views)]
    return Component(
        {n: np.eye(4) for n in names},
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, int),
        error,
        camera,
        rec=object(),
        cameras=dict.fromkeys(names, camera),
    )


def test_radial_is_refined_and_kept_when_asked_for(tmp_path, monkeypatch):
    """Asked for by name, RADIAL is the one lens refined and it is kept even where it barely
    lowers the error (auto would keep the pinhole: 0.99 px is not 15 % below 1.0 px)."""
    pinhole = {"model": "SIMPLE_PINHOLE", "params": [300.0, 200, 150], "width": 400, "height": 300}
    radial = {"model": "RADIAL", "params": [301.0, 200, 150, -0.02, 0.003], "width": 400,
              "height": 300}  # fmt: skip
    refined = []

    def refine(result, base, model):
        refined.append(model)
        return _component(radial if model == "RADIAL" else {**radial, "model": model}, 0.99), 0.0

    monkeypatch.setattr(stage, "refine_camera", refine)
    monkeypatch.setattr(stage, "_retriangulated", lambda result, comp: (comp, "kept"))
    result = SfmResult([_component(pinhole, 1.0)])
    inp = PoseInput(tmp_path, [], None, {}, None)
    comps, spec, choice = stage.choose_camera_model(
        result, inp, PoseConfig(camera_model="radial"), CameraSpec("SIMPLE_PINHOLE")
    )
    assert refined == ["RADIAL"]
    assert choice["model"] == "RADIAL" and "asked for radial" in choice["reason"]
    assert spec.model == "RADIAL" and spec.params == tuple(radial["params"])
    assert comps[0].camera is radial


def test_known_intrinsics_start_a_radial_camera():
    cam = Pinhole(300.0, 300.0, 200.0, 150.0, 400, 300, Distortion(k1=-0.05, k2=0.01))
    spec = camera_spec_from_pinhole(cam, "RADIAL", refine_extra=True)
    assert spec == CameraSpec("RADIAL", (300.0, 200.0, 150.0, -0.05, 0.01), False, True)
    with pytest.raises(ValueError, match="RADIAL .* cannot hold"):
        camera_spec_from_pinhole(Pinhole(300.0, 310.0, 200.0, 150.0, 400, 300), "RADIAL")
