"""Masks beside a capture's photos: found by name, turned upright with an EXIF-rotated photo,
refused at any other size before SfM."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from pipeline.core.imageio import read_image, read_image_header
from pipeline.pose.config import PoseError
from pipeline.pose.inputs import discover, mask_in_stored_order, upright_mask
from pipeline.pose.output import copy_views

EXIF_ORIENTATION = 0x0112
STORED = (48, 32)  # (w, h) of the stored pixels; viewed upright as 32 x 48 (orientation 6)


def _pattern() -> np.ndarray:
    """``[h, w]`` uint8 in stored order: a bright block in one corner, so any turn shows."""
    m = np.zeros((STORED[1], STORED[0]), np.uint8)
    m[:10, :16] = 255
    return m


def _capture(root, orientation: int = 6, mask_size=STORED, mask_name="a.png"):
    """``root/images/a.jpg`` (the pattern, stored with EXIF ``orientation``) and its mask in
    ``root/masks/``: the same pattern in stored order, resized to ``mask_size``."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = orientation
    Image.fromarray(_pattern()).convert("RGB").save(
        root / "images" / "a.jpg", quality=98, exif=exif
    )
    Image.fromarray(_pattern()).resize(mask_size, Image.NEAREST).save(root / "masks" / mask_name)
    return root / "images" / "a.jpg", root / "masks" / mask_name


def test_a_mask_in_the_photos_stored_order_is_turned_upright_with_it(tmp_path):
    photo, mask = _capture(tmp_path)
    head = read_image_header(photo)
    assert (head.width, head.height) == (32, 48)  # viewed upright
    assert mask_in_stored_order(mask, head)
    up = upright_mask(mask, head)[..., 0]
    viewed = read_image(photo)[..., 0]
    assert up.shape == viewed.shape == (48, 32)
    assert np.abs(up - viewed).max() < 0.1  # the mask covers what the photo shows


def test_a_mask_already_upright_is_kept_as_it_is(tmp_path):
    photo, mask = _capture(tmp_path, mask_size=(32, 48))
    assert not mask_in_stored_order(mask, read_image_header(photo))


def test_a_mask_of_another_size_is_refused_naming_both(tmp_path):
    photo, mask = _capture(tmp_path, mask_size=(24, 16))
    with pytest.raises(PoseError, match=r"a\.png: a 24x16 mask for a 32x48 photo \(stored 48x32"):
        mask_in_stored_order(mask, read_image_header(photo))
    # an unrotated photo accepts only its own size
    photo, mask = _capture(tmp_path / "flat", orientation=1, mask_size=(32, 48))
    with pytest.raises(PoseError, match="a 32x48 mask for a 48x32 photo: a mask must"):
        mask_in_stored_order(mask, read_image_header(photo))


@pytest.mark.parametrize("name", ["a.jpg", "a.png", "a.jpg.png"])
def test_masks_beside_images_are_found_by_the_names_capture_tools_write(tmp_path, name):
    _capture(tmp_path, mask_name=name)
    (frame,) = discover(tmp_path)[0]
    assert frame.mask_src == tmp_path / "masks" / name


def test_a_bare_folder_without_masks_has_none(tmp_path):
    _capture(tmp_path)
    for p in (tmp_path / "masks").iterdir():
        p.unlink()
    assert discover(tmp_path)[0][0].mask_src is None


def test_the_dataset_gets_the_mask_upright_as_png(tmp_path):
    _capture(tmp_path / "in")
    frames = discover(tmp_path / "in")[0]
    out = tmp_path / "out"
    out.mkdir()
    (entry,) = copy_views(out, frames, np.eye(4)[None])
    assert entry["mask_path"] == "masks/a.png"
    written = read_image(out / entry["mask_path"])
    image = read_image(out / entry["file_path"])
    assert written.shape[:2] == image.shape[:2] == (48, 32)  # both upright
    assert np.abs(written[..., 0] - image[..., 0]).max() < 0.1
    assert json.dumps(entry)  # a transforms.json frame
