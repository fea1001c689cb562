"""Every number a scene file may hold is checked before Mitsuba sees it (synth.scene): finite, in
its range, of the right length; the refusal names the file, the key path and the allowed range."""

from __future__ import annotations

import copy
import json

import pytest

from pipeline.commands.main import main
from synth.scene import SceneError, load_scene_file

INF, NAN = float("inf"), float("nan")

BASE = {
    "name": "numbers",
    "meshes": [{"shape": "sphere", "material": "m"}],
    "materials": {
        "m": {"type": "plastic", "texture": {"kind": "checker", "width": 64, "height": 32}},
        "glow": {"type": "emitter"},
    },
    "lighting": {
        "environment": {"type": "constant", "radiance": 0.5},
        "lights": [{"type": "point", "position": [0, 0, 3], "intensity": 5.0}],
    },
    "camera": {"rig": "orbit", "radius": 3.0},
}

# (key path to set, value, the key path the message names, the range it names)
CASES = [
    ("camera.radius", INF, "camera.radius", "(0, 1e+06]"),
    ("camera.radius", 1e308, "camera.radius", "(0, 1e+06]"),
    ("camera.radius", NAN, "camera.radius", "(0, 1e+06]"),
    ("camera.fov_deg", NAN, "camera.fov_deg", "(0, 180)"),
    ("camera.target", [0, -INF, 0], "camera.target[1]", "[-1e+06, 1e+06]"),
    ("camera.up", [0, 0, 0], "camera.up", "zero vector"),
    ("camera.elevation_deg", 120, "camera.elevation_deg", "[-90, 90]"),
    ("camera.min_elevation_deg", 90, "camera.min_elevation_deg", "[-90, 90)"),
    ("camera.spiral_turns", INF, "camera.spiral_turns", "[-1000, 1000]"),
    ("camera.views", 0, "camera.views", "[1, 100000]"),
    ("meshes.0.translate", [INF, 0, 0], "meshes[0].translate[0]", "[-1e+06, 1e+06]"),
    ("meshes.0.rotate_deg", [0, 1e308, 0], "meshes[0].rotate_deg[1]", "[-360, 360]"),
    ("meshes.0.scale", 0.0, "meshes[0].scale", "1e-06 <= |meshes[0].scale| <= 1e+06"),
    ("meshes.0.scale", [1, NAN, 1], "meshes[0].scale[1]", "1e-06 <="),
    ("meshes.0.shape_seed", -1, "meshes[0].shape_seed", "[0, 9223372036854775807]"),
    ("materials.m.color", [-1, NAN, 2], "materials.m.color[0]", "[0, 1]"),
    ("materials.m.color", [0.5, NAN, 0.5], "materials.m.color[1]", "[0, 1]"),
    ("materials.m.roughness", NAN, "materials.m.roughness", "(0, 1]"),
    ("materials.m.ior", INF, "materials.m.ior", "[1, 10]"),
    ("materials.glow.radiance", -5.0, "materials.glow.radiance", "[0, 1e+06]"),
    ("materials.glow.radiance", [1, 1, INF], "materials.glow.radiance[2]", "[0, 1e+06]"),
    ("materials.m.texture.width", 10**9, "materials.m.texture.width", "[1, 16384]"),
    ("materials.m.texture.tiles", 0, "materials.m.texture.tiles", "[1, 16384]"),
    ("materials.m.texture.repeat", INF, "materials.m.texture.repeat", "(0, 10000]"),
    ("materials.m.texture.colors", [[0, 0, 0], [2, 0, 0]], "texture.colors[1][0]", "[0, 1]"),
    ("materials.m.texture.colors", [[0, 0, 0]], "texture.colors of a checker", "2 colours"),
    ("materials.m.texture.min_radius", 0.0, "texture.min_radius", "[1, 16384]"),
    ("materials.m.texture.seed", -3, "materials.m.texture.seed", "[0, "),
    ("lighting.environment.radiance", NAN, "lighting.environment.radiance", "[0, 1e+06]"),
    ("lighting.environment.sun_elevation_deg", -100, "sun_elevation_deg", "[-90, 90]"),
    ("lighting.lights.0.position", [0, 0, 1e308], "lighting.lights[0].position[2]", "[-1e+06"),
    ("lighting.lights.0.intensity", INF, "lighting.lights[0].intensity", "[0, 1e+06]"),
    ("lighting.lights.0.direction", [0, 0, 0], "lighting.lights[0].direction", "zero vector"),
    ("splits.val", NAN, "splits.val", "[0, 1)"),
    ("jpeg_quality", 0, "jpeg_quality", "[1, 100]"),
]


def set_key(d: dict, path: str, value) -> dict:
    """A copy of ``d`` with ``path`` (dots; list indices as numbers) set to ``value``."""
    d = copy.deepcopy(d)
    *parents, last = path.split(".")
    node = d
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    node[int(last) if isinstance(node, list) else last] = value
    return d


def write_json_scene(tmp_path, scene: dict):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))  # Infinity and NaN, as Python's json reads them
    return path


def test_the_base_scene_is_valid(tmp_path):
    load_scene_file(write_json_scene(tmp_path, BASE))


@pytest.mark.parametrize("path, value, key, allowed", CASES)
def test_a_number_out_of_range_is_refused_naming_file_key_and_range(
    tmp_path, path, value, key, allowed
):
    scene = write_json_scene(tmp_path, set_key(BASE, path, value))
    with pytest.raises(SceneError) as e:
        load_scene_file(scene)
    msg = str(e.value)
    assert msg.startswith(f"{scene}: ") and key in msg and allowed in msg, msg


TOML = """name = "issue30"
[[meshes]]
shape = "sphere"
material = "m"
translate = {translate}
[materials.m]
color = {color}
[camera]
radius = {radius}
"""


@pytest.mark.parametrize(
    "field, value, key",
    [
        ("radius", "inf", "camera.radius"),
        ("radius", "1e308", "camera.radius"),
        ("color", "[-1, nan, 2]", "materials.m.color[0]"),
        ("translate", "[inf, 0, 0]", "meshes[0].translate[0]"),
    ],
)
def test_the_cli_refuses_the_numbers_of_issue_30_before_rendering(
    tmp_path, capsys, field, value, key
):
    """``nerflab synth`` on such a scene file: exit 2, one line naming file, key and range, nothing
    written (on the old code the numbers reached Mitsuba and crashed with a traceback)."""
    good = {"translate": "[0, 0, 0]", "color": "[0.5, 0.5, 0.5]", "radius": "3.0"}
    scene = tmp_path / "s.toml"
    scene.write_text(TOML.format(**{**good, field: value}))
    out = tmp_path / "out"
    rc = main(["synth", "--scene", str(scene), "--out", str(out), "--res", "8", "--views", "2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"nerflab synth: error: {scene}: {key} must be"), err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]
