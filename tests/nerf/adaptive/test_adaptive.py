"""The adaptive rules on code-made inputs."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from nerf import config as C
from nerf.adaptive import rules as adaptive
from nerf.adaptive.rules import decide
from nerf.data.loader import SceneData, load_dataset
from tests.helpers import to_blender_layout


def test_diffuse_scene_turns_view_dependence_off_and_glossy_on(tiny_sphere, tmp_path):
    d = load_dataset(tiny_sphere)
    cfg, dec = adaptive.decide(C.get_preset("fast"), d)
    assert cfg.field.view_dependence is False
    assert "diffuse" in next(x.reason for x in dec if x.name == "view_dependence")
    d.meta = dict(d.meta, view_dependent=True, view_dependent_materials=["lacquer"])
    cfg, _ = adaptive.decide(C.get_preset("fast"), d)
    assert cfg.field.view_dependence is True
    # A config (or --no-view-dependence) that switched it off stays off on a glossy scene.
    off = C.replace(C.get_preset("fast"), field={"view_dependence": False})
    cfg, dec = adaptive.decide(off, d)
    assert cfg.field.view_dependence is False
    assert "configuration" in next(x.reason for x in dec if x.name == "view_dependence")
    d.meta = {}
    assert (
        adaptive.view_dependence(d)[0] is None
    )  # unknown (data from elsewhere): the trainer's probe decides


def test_small_object_gives_a_tight_box_and_low_resolution(tiny_sphere):
    d = load_dataset(tiny_sphere)
    lo, hi = np.array(d.box.lo), np.array(d.box.hi)
    assert (
        np.all(lo > -1.2) and np.all(hi < 1.2) and np.all(lo < -1.0) and np.all(hi > 1.0)
    )  # the unit sphere, padded
    cfg, dec = adaptive.decide(C.get_preset("balanced"), d)
    # 32x32 images resolve little: the finest level stays far below the preset's 1024.
    assert cfg.field.finest_resolution < 100
    assert cfg.field.log2_table_size <= 16
    assert cfg.sampling.occupancy_resolution <= 32


def test_rules_follow_the_pixel_footprint():
    assert adaptive.finest_resolution(2.0, 0.01) == 200
    assert adaptive.finest_resolution(2.0, 0.001) == 2000
    assert adaptive.pe_frequencies(1024) == 9 and adaptive.pe_frequencies(16) == 4


def _background_cases(tiny_sphere) -> dict[str, SceneData]:
    """The rule's inputs: transparent renders, opaque ones, 1% transparent (the threshold),
    no alpha."""
    transparent = load_dataset(tiny_sphere)
    opaque = load_dataset(tiny_sphere)
    opaque.splits["train"].alphas[:] = 1.0  # an opaque, environment-visible capture
    at_threshold = load_dataset(tiny_sphere)
    a = at_threshold.splits["train"].alphas
    a[:] = 1.0
    a.reshape(-1)[: int(a.size * adaptive.TRANSPARENT_FRACTION)] = 0.0
    no_alpha = load_dataset(tiny_sphere)
    no_alpha.splits["train"] = dataclasses.replace(
        no_alpha.splits["train"], alphas=None
    )  # RGB images
    return {
        "transparent": transparent,
        "opaque": opaque,
        "at_threshold": at_threshold,
        "no_alpha": no_alpha,
    }


def test_background_rule(tiny_sphere):
    cases = _background_cases(tiny_sphere)
    assert adaptive.background(cases["transparent"])[0] == "auto"
    assert "transparent" in adaptive.background(cases["transparent"])[1]
    for name in ("opaque", "at_threshold", "no_alpha"):
        assert adaptive.background(cases[name])[0] == "learned", name


def _lines_executed(fn, inputs) -> set[int]:
    """Source lines of ``fn`` that run over ``inputs`` (a line tracer on ``fn``'s frames only)."""
    seen: set[int] = set()

    def trace(frame, event, arg):
        if frame.f_code is not fn.__code__:
            return None
        if event == "line":
            seen.add(frame.f_lineno)
        return trace

    old = sys.gettrace()
    sys.settrace(trace)
    try:
        for x in inputs:
            fn(x)
    finally:
        sys.settrace(old)
    return seen


def test_every_line_of_the_background_rule_is_reachable(tiny_sphere):
    """The rule has no dead branch: its cases (above) run every line of it."""
    code = adaptive.background.__code__
    body = {ln for _, _, ln in code.co_lines() if ln is not None and ln != code.co_firstlineno}
    assert (
        body - _lines_executed(adaptive.background, _background_cases(tiny_sphere).values())
        == set()
    )


def test_the_bounds_decision_says_where_the_box_came_from(tiny_sphere, tmp_path):
    cfg = C.get_preset("fast")
    _, with_meta = decide(cfg, load_dataset(tiny_sphere))
    _, foreign = decide(cfg, load_dataset(to_blender_layout(tiny_sphere, tmp_path / "bl")))
    by_name = {d.name: d for d in with_meta}, {d.name: d for d in foreign}
    assert (
        by_name[0]["bounds"].value["source"] == "aabb"
        and "synth meta" in by_name[0]["bounds"].reason
    )
    assert by_name[1]["bounds"].value["source"] == "visual_hull"
    assert "carved with 5 training silhouettes" in by_name[1]["bounds"].reason


def test_background_texture_resolves_a_training_pixel(tiny_sphere):
    """The finest level has at least 2 pi fl columns (a texel per pixel angle),
    one level fewer would not."""
    from nerf.components.background import BASE_ROWS, EnvironmentTexture

    d = load_dataset(tiny_sphere)
    v = d.splits["train"]
    for fl in (20.0, 246.0, 700.0, 1e5):
        v.cams[:] = [c._replace(fl_x=fl, fl_y=fl) for c in v.cams]
        levels, why = adaptive.background_levels(d)
        cols = 2 * BASE_ROWS << (levels - 1)
        if levels < adaptive.MAX_BACKGROUND_LEVELS:
            assert cols >= 2 * np.pi * fl > cols / 2, fl
        else:
            assert cols / 2 < 2 * np.pi * fl and ("capped" in why) == (cols < 2 * np.pi * fl), fl
        assert EnvironmentTexture(levels).levels[-1].shape[-1] == cols
    assert adaptive.background_levels(d)[0] == adaptive.MAX_BACKGROUND_LEVELS  # fl 1e5: the cap
    # Decided only for a learned texture background; a transparent-background object needs none.
    opaque = _background_cases(tiny_sphere)["opaque"]
    cfg, dec = decide(C.get_preset("fast"), opaque)
    assert cfg.data.background_levels == adaptive.background_levels(opaque)[0]
    assert "background_levels" not in {
        x.name for x in decide(C.get_preset("fast"), load_dataset(tiny_sphere))[1]
    }
