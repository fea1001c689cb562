"""Datasets written the way data from elsewhere arrives:
the Blender layout and a bare image folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nerf.data.loader import load_dataset
from pipeline.core import imageio
from synth.dataset import RenderConfig, synthesize
from synth.layouts import MARKER


@pytest.fixture(scope="module")
def blender(tmp_path_factory):
    out = tmp_path_factory.mktemp("layouts") / "blender"
    synthesize("sphere", out, RenderConfig(res=32, views=10, spp=8, seed=0, layout="blender"))
    return out


def test_blender_layout_is_the_original_one(blender):
    names = sorted(p.name for p in blender.iterdir())
    assert names == [
        MARKER,
        "test",
        "train",
        "transforms_test.json",
        "transforms_train.json",
        "transforms_val.json",
        "val",
    ]
    for split in ("train", "val", "test"):
        t = json.loads((blender / f"transforms_{split}.json").read_text())
        assert set(t) == {
            "camera_angle_x",
            "frames",
        }  # no aabb, no intrinsics beyond the field of view
        for k, f in enumerate(t["frames"]):
            assert f["file_path"] == f"./{split}/r_{k}" and set(f) == {
                "file_path",
                "rotation",
                "transform_matrix",
            }
            img = imageio.read_image(blender / split / f"r_{k}.png")
            assert img.shape == (32, 32, 4)  # RGBA


def test_blender_layout_loads_like_the_nerflab_dataset(blender, tmp_path):
    full = tmp_path / "full"
    synthesize("sphere", full, RenderConfig(res=32, views=10, spp=8, seed=0))
    bl, nl = load_dataset(blender), load_dataset(full)
    assert bl.layout == "blender" and nl.layout == "nerflab" and bl.meta == {}
    for s in ("train", "val", "test"):
        np.testing.assert_array_equal(bl.splits[s].images, nl.splits[s].images)
        np.testing.assert_allclose(bl.splits[s].poses, nl.splits[s].poses)
        assert bl.splits[s].cams[0].fl_x == pytest.approx(nl.splits[s].cams[0].fl_x)


def test_image_folder_holds_only_opaque_images(tmp_path):
    out = tmp_path / "images"
    r = synthesize("sphere", out, RenderConfig(res=24, views=9, spp=4, seed=0, layout="images"))
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "images"]
    files = sorted((out / "images").iterdir())
    assert len(files) == 9
    img = imageio.read_image(files[0])
    assert img.shape == (24, 24, 3)
    assert np.allclose(img[0, 0], 1.0)  # the transparent corner, composited over white
    again = synthesize("sphere", out, RenderConfig(res=24, views=9, spp=4, seed=0, layout="images"))
    assert not r.skipped and again.skipped  # the hidden fingerprint keeps an unchanged dataset
