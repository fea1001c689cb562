"""One dataset class for three layouts: nerflab synth, Blender NeRF-synthetic, nerfstudio."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from nerf.config import DataConfig
from nerf.data.loader import load_dataset
from pipeline.core import imageio
from pipeline.core.errors import DatasetError
from tests.helpers import load_transforms, to_blender_layout


def test_nerflab_layout(tiny_sphere):
    d = load_dataset(tiny_sphere)
    assert d.layout == "nerflab" and d.has_alpha and d.background == (1.0, 1.0, 1.0)
    tr = d.splits["train"]
    assert tr.images.shape[1:] == (32, 32, 3) and tr.images.dtype == np.float32
    assert 0.0 <= tr.images.min() and tr.images.max() <= 1.0
    # Background pixels are white after linear compositing; the box is the padded AABB.
    assert np.allclose(tr.images[0][tr.alphas[0] == 0], 1.0)
    assert d.box.lo[0] < -1.0 < d.box.lo[0] + 0.2
    # Linear decoding: a pixel equals linear(sRGB) * a + (1 - a).
    png = imageio.read_image(tiny_sphere / tr.names[0])
    expect = imageio.linear_from_srgb(png[..., :3]) * png[..., 3:] + (1 - png[..., 3:])
    np.testing.assert_allclose(tr.images[0], expect, atol=1e-6)


def test_blender_layout_matches_nerflab(tiny_sphere, tmp_path):
    bl = load_dataset(to_blender_layout(tiny_sphere, tmp_path / "bl"))
    nl = load_dataset(tiny_sphere)
    assert bl.layout == "blender"
    for s in ("train", "val", "test"):
        np.testing.assert_allclose(bl.splits[s].images, nl.splits[s].images, atol=1e-7)
        np.testing.assert_allclose(bl.splits[s].poses, nl.splits[s].poses)
        assert bl.splits[s].cams[0].fl_x == pytest.approx(nl.splits[s].cams[0].fl_x)
    # No AABB in this layout: the box is the visual hull of the silhouettes;
    # it holds the unit sphere.
    assert bl.box_source == "visual_hull" and nl.box_source == "aabb"
    assert np.all(np.array(bl.box.lo) <= -1.0) and np.all(np.array(bl.box.hi) >= 1.0)
    # (five training views at 32x32 constrain little:
    # the tightness is tested with the default rig in test_bounds)


def test_nerfstudio_layout_with_masks_and_per_frame_intrinsics(tiny_sphere, tmp_path):
    t = load_transforms(tiny_sphere)
    dst = tmp_path / "ns"
    (dst / "rgb").mkdir(parents=True)
    (dst / "masks").mkdir()
    frames = []
    for i, f in enumerate(t["frames"]):
        rgba = imageio.read_image(tiny_sphere / f["file_path"])
        imageio.write_png(dst / "rgb" / f"{i}.png", rgba[..., :3])  # RGB only
        shutil.copy(tiny_sphere / f["mask_path"], dst / "masks" / f"{i}.png")
        frames.append(
            {
                "file_path": f"rgb/{i}.png",
                "mask_path": f"masks/{i}.png",
                "fl_x": t["fl_x"],
                "fl_y": t["fl_y"],
                "cx": t["cx"],
                "cy": t["cy"],
                "transform_matrix": f["transform_matrix"],
            }
        )
    (dst / "transforms.json").write_text(
        json.dumps({"camera_model": "PINHOLE", "w": 32, "h": 32, "frames": frames})
    )
    d = load_dataset(dst)
    assert d.layout == "nerfstudio" and d.has_alpha
    assert (
        len(d.splits["test"]) == 1 and len(d.splits["val"]) == 1 and len(d.splits["train"]) == 6
    )  # every 8th


def test_downscale_scales_intrinsics(tiny_sphere):
    d1 = load_dataset(tiny_sphere)
    d2 = load_dataset(tiny_sphere, DataConfig(downscale=2))
    c1, c2 = d1.splits["train"].cams[0], d2.splits["train"].cams[0]
    assert (
        (c2.w, c2.h) == (16, 16)
        and c2.fl_x == pytest.approx(c1.fl_x / 2)
        and c2.cx == pytest.approx(c1.cx / 2)
    )
    assert math.isclose(2 * math.atan(c2.w / 2 / c2.fl_x), 2 * math.atan(c1.w / 2 / c1.fl_x))
    np.testing.assert_allclose(
        d2.splits["train"].images[0].mean(), d1.splits["train"].images[0].mean(), atol=1e-5
    )


def test_n_train_images(tiny_sphere):
    assert len(load_dataset(tiny_sphere, DataConfig(n_train_images=2)).splits["train"]) == 2
    with pytest.raises(DatasetError, match="n_train_images"):
        load_dataset(tiny_sphere, DataConfig(n_train_images=99))


def test_bad_datasets(tmp_path, tiny_sphere):
    with pytest.raises(DatasetError, match="not found"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a dataset"):
        load_dataset(tmp_path / "empty")
    bad = tmp_path / "bad"
    shutil.copytree(tiny_sphere, bad)
    (bad / "transforms.json").write_text("{ not json")
    with pytest.raises(DatasetError, match=r"transforms.json: damaged \(not valid JSON"):
        load_dataset(bad)
    broken = tmp_path / "broken"
    shutil.copytree(tiny_sphere, broken)
    t = load_transforms(broken)
    (broken / t["frames"][0]["file_path"]).write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="cannot read image"):
        load_dataset(broken)
