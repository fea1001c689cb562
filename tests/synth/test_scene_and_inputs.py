"""Scene files, built-in scenes and bad input: each bad input gets its error and writes nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

import synth.scene
from pipeline.commands.main import main
from synth.dataset import RenderConfig, prepare, render_dataset, synthesize
from synth.scene import BUILTIN_SCENES, SceneError, get_scene, load_scene_file
from tests.helpers import synth_argv

SCENE_TOML = """
name = "from_file"
[[meshes]]
file = "{mesh}"
material = "m"
scale = 0.8
[materials.m]
type = "plastic"
roughness = 0.2
texture = {{ kind = "checker", tiles = 8 }}
[camera]
rig = "sphere"
radius = 3.0
"""


def write_obj(path, vertices, faces):
    lines = [f"v {x} {y} {z}" for x, y, z in vertices] + [
        f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def tetra(tmp_path, name="tetra.obj"):
    v = [(1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1)]
    f = [(0, 1, 2), (0, 3, 1), (0, 2, 3), (1, 3, 2)]
    return write_obj(tmp_path / name, v, f)


def test_builtin_scenes_include_required_kinds():
    for name in ("default", "glossy", "multi", "untextured"):
        assert name in BUILTIN_SCENES
    assert get_scene("glossy").view_dependent_materials  # glossy is view-dependent
    assert not get_scene("default").view_dependent_materials
    assert len(get_scene("multi").meshes) >= 3
    assert all(m.texture is None for m in get_scene("untextured").materials.values())


@pytest.mark.parametrize("suffix", [".toml", ".yaml"])
def test_scene_file_round_trip(tmp_path, suffix):
    mesh = tetra(tmp_path)
    if suffix == ".toml":
        text = SCENE_TOML.format(mesh=mesh.name)
    else:
        text = (
            f"name: from_file\nmeshes:\n  - file: {mesh.name}\n    material: m\n    scale: 0.8\n"
            "materials:\n  m:\n    type: plastic\n    roughness: 0.2\n"
            "    texture: {kind: checker, tiles: 8}\n"
            "camera:\n  rig: sphere\n  radius: 3.0\n"
        )
    path = tmp_path / f"scene{suffix}"
    path.write_text(text)
    scene = load_scene_file(path)
    assert scene.materials["m"].type == "plastic" and scene.materials["m"].texture.tiles == 8
    assert scene.camera.rig == "sphere" and scene.view_dependent_materials == ["m"]
    out = tmp_path / "ds"
    synthesize(str(path), out, RenderConfig(res=16, views=4, spp=4))
    meta = json.loads((out / "meta.json").read_text())
    assert meta["view_dependent"] is True
    assert meta["inputs"] and list(meta["inputs"])[0].endswith("tetra.obj")
    np.testing.assert_allclose(meta["aabb"], [[-0.8] * 3, [0.8] * 3], atol=1e-6)


def _scene_file(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def bad_cases(tmp_path):
    good_mesh = tetra(tmp_path)
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(b"\x00\xff not a mesh \x13" * 10)
    empty = write_obj(tmp_path / "empty.obj", [], [])
    nan = write_obj(tmp_path / "nan.obj", [(0, 0, 0), (1, 0, 0), (float("nan"), 1, 0)], [(0, 1, 2)])
    base = '[[meshes]]\nfile = "{f}"\nmaterial = "m"\n[materials.m]\ntype = "diffuse"\n'
    return {
        "missing mesh": (
            _scene_file(tmp_path, base.format(f="nope.obj"), "a.toml"),
            RenderConfig(),
            "not found",
        ),
        "unreadable mesh": (
            _scene_file(tmp_path, base.format(f=garbage.name), "b.toml"),
            RenderConfig(),
            "garbage.obj",
        ),
        "empty mesh": (
            _scene_file(tmp_path, base.format(f=empty.name), "c.toml"),
            RenderConfig(),
            "empty",
        ),
        "non-finite vertices": (
            _scene_file(tmp_path, base.format(f=nan.name), "d.toml"),
            RenderConfig(),
            "non-finite",
        ),
        "unknown material": (
            _scene_file(
                tmp_path,
                base.format(f=good_mesh.name).replace('material = "m"', 'material = "x"'),
                "e.toml",
            ),
            RenderConfig(),
            "unknown material 'x'",
        ),
        "unknown material type": (
            _scene_file(
                tmp_path, base.format(f=good_mesh.name).replace('"diffuse"', '"velvet"'), "f.toml"
            ),
            RenderConfig(),
            "materials.m.type must be one of",
        ),
        "camera inside object": (
            _scene_file(
                tmp_path, base.format(f=good_mesh.name) + "[camera]\nradius = 0.2\n", "g.toml"
            ),
            RenderConfig(views=4),
            "inside mesh",
        ),
        "zero views": ("default", RenderConfig(views=0), "views must be a positive number"),
        "resolution 0": (
            "default",
            RenderConfig(res=0),
            "res .image width = height. must be a positive",
        ),
        "unknown key": (
            _scene_file(
                tmp_path, base.format(f=good_mesh.name) + "[camera]\nradious = 3\n", "h.toml"
            ),
            RenderConfig(),
            "unknown key",
        ),
        "unknown top-level key": (
            _scene_file(tmp_path, "colour = 1\n" + base.format(f=good_mesh.name), "i.toml"),
            RenderConfig(),
            "colour",
        ),
        "bad toml": (
            _scene_file(tmp_path, "[[meshes]\n", "j.toml"),
            RenderConfig(),
            "cannot parse",
        ),
        "no meshes": (
            _scene_file(tmp_path, "name = 'x'\nmeshes = []\n[materials.m]\n", "k.toml"),
            RenderConfig(),
            "no meshes",
        ),
    }


CASES = [
    "missing mesh",
    "unreadable mesh",
    "empty mesh",
    "non-finite vertices",
    "unknown material",
    "unknown material type",
    "camera inside object",
    "zero views",
    "resolution 0",
    "unknown key",
    "unknown top-level key",
    "bad toml",
    "no meshes",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_errors_and_writes_nothing(tmp_path, case):
    scene, cfg, message = bad_cases(tmp_path)[case]
    out = tmp_path / "out"
    with pytest.raises(SceneError, match=message) as info:
        synthesize(str(scene), out, cfg)
    if hasattr(scene, "name") and case not in ("zero views", "resolution 0"):
        assert (
            str(scene) in str(info.value) or "scene" in str(info.value) or ".obj" in str(info.value)
        )
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_cli_reports_error_and_exit_code(tmp_path, capsys):
    rc = main(["synth", "--scene", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "not found" in err
    assert not (tmp_path / "o").exists()


def test_unknown_builtin_lists_the_builtins():
    with pytest.raises(SceneError, match="default"):
        get_scene("no_such_scene")


def test_rerender_is_skipped_unless_forced(tmp_path):
    out = tmp_path / "ds"
    cfg = RenderConfig(res=16, views=3, spp=2)
    first = synthesize("default", out, cfg)
    assert not first.skipped
    stamp = (out / "meta.json").stat().st_mtime_ns
    second = synthesize("default", out, cfg)
    assert second.skipped and (out / "meta.json").stat().st_mtime_ns == stamp
    third = synthesize("default", out, cfg, force=True)
    assert not third.skipped and (out / "meta.json").stat().st_mtime_ns != stamp
    # A different config does not silently overwrite an existing dataset.
    with pytest.raises(SceneError, match="exists and holds something else"):
        synthesize("default", out, RenderConfig(res=16, views=4, spp=2))


def test_interrupted_render_leaves_no_dataset(tmp_path, monkeypatch):
    out = tmp_path / "ds"
    prepared = prepare("default", RenderConfig(res=16, views=4, spp=2))

    def boom(i, n):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_dataset(prepared, out, progress=boom)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_interrupted_rerender_keeps_the_old_dataset(tmp_path):
    out = tmp_path / "ds"
    synthesize("default", out, RenderConfig(res=16, views=3, spp=2))
    before = (out / "meta.json").read_text()

    def boom(i, n):
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        render_dataset(
            prepare("default", RenderConfig(res=16, views=3, spp=2)), out, force=True, progress=boom
        )
    assert (out / "meta.json").read_text() == before


def test_cli_names_the_flag_that_replaces_an_occupied_output(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(synth_argv("default", out, res=16, views=3, spp=2)) == 2
    err = capsys.readouterr().err
    assert "exists and holds something else" in err and "--force" in err
    assert (out / "notes.txt").read_text() == "mine"  # nothing of the user's is touched
    (tmp_path / "file").write_text("x")
    assert main(synth_argv("default", tmp_path / "file", res=16, views=3)) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_scene_files_parse_where_tomllib_does_not_exist(monkeypatch, tmp_path):
    """pyproject promises Python 3.10, which has no tomllib: the module must take tomli there."""
    import importlib.util
    import sys

    monkeypatch.setattr(sys, "version_info", (3, 10, 13, "final", 0))
    monkeypatch.setitem(sys.modules, "tomllib", None)  # `import tomllib` raises, as on 3.10
    spec = importlib.util.spec_from_file_location("scene_as_on_py310", synth.scene.__file__)
    scene_310 = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, scene_310)  # dataclasses look their module up there
    spec.loader.exec_module(scene_310)
    assert scene_310.tomllib.__name__ == "tomli"
    path = tmp_path / "s.toml"
    path.write_text(
        'name = "t"\n[[meshes]]\nshape = "sphere"\nmaterial = "m"\n'
        '[materials.m]\ntype = "diffuse"\n'
    )
    assert scene_310.load_scene_file(path).name == "t"


def test_a_scenes_own_view_count_is_a_default_and_not_part_of_its_fingerprint():
    import argparse
    import dataclasses

    from pipeline.commands.synth import add_arguments
    from synth.dataset import _fingerprinted_scene

    capture = get_scene("capture")
    assert capture.camera.views == 48 and get_scene("default").camera.views is None
    other = dataclasses.replace(capture, camera=dataclasses.replace(capture.camera, views=12))
    assert _fingerprinted_scene(other) == _fingerprinted_scene(capture)
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert (
        p.parse_args(["--scene", "capture", "--out", "x"]).views is None
    )  # resolved from the scene
