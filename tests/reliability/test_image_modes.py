"""Every PIL image mode decodes by its documented rule (pipeline.core.imageio.read_image), in the
reader and in the dataset loader: palette colours (not indices), CMYK without a false alpha, grey +
alpha."""

from __future__ import annotations

import json
import logging
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageOps

from nerf.config import DataConfig
from nerf.data.loader import load_dataset
from pipeline.core.conventions import look_at_opengl
from pipeline.core.errors import DatasetError
from pipeline.core.imageio import (
    ImageError,
    image_from_pil,
    linear_from_srgb,
    read_image,
    read_image_header,
)

# 4 x 3 test pattern (w x h): every pixel differs from every other
RGB = np.array(
    [
        [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]],
        [[0, 0, 0], [10, 20, 30], [200, 100, 50], [128, 128, 128]],
        [[1, 2, 3], [250, 240, 230], [60, 0, 90], [17, 34, 51]],
    ],
    np.uint8,
)  # [3, 4, 3]
ALPHA = np.array([[255, 0, 128, 64], [32, 255, 1, 200], [100, 150, 250, 255]], np.uint8)  # [3, 4]
GREY = RGB[..., 1]  # [3, 4]


def _saved(tmp_path: Path, im: Image.Image, name: str, **kw) -> Path:
    path = tmp_path / name
    im.save(path, **kw)
    return path


def _png16(path: Path, a: np.ndarray) -> Path:
    """A 16-bit-per-sample PNG of ``[h, w, c]`` uint16 (c = 1..4),
    written by hand (PIL cannot write one)."""
    h, w, c = a.shape
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + a[y].astype(">u2").tobytes() for y in range(h))  # filter 0 on each row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 16, colour_type, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    return path


def _grey3(g) -> np.ndarray:
    return np.repeat(np.asarray(g, np.float32)[..., None], 3, -1)


def test_rgb_and_rgba_png_are_code_values_over_255(tmp_path):
    rgb = read_image(_saved(tmp_path, Image.fromarray(RGB, "RGB"), "rgb.png"))
    np.testing.assert_array_equal(rgb, RGB / np.float32(255))
    rgba = read_image(
        _saved(tmp_path, Image.fromarray(np.dstack([RGB, ALPHA]), "RGBA"), "rgba.png")
    )
    assert rgba.shape == (3, 4, 4) and rgba.dtype == np.float32
    np.testing.assert_array_equal(
        rgba[..., :3], RGB / np.float32(255)
    )  # straight: colour not scaled by alpha
    np.testing.assert_array_equal(rgba[..., 3], ALPHA / np.float32(255))


def test_grey_becomes_three_equal_channels(tmp_path):
    out = read_image(_saved(tmp_path, Image.fromarray(GREY, "L"), "l.png"))
    np.testing.assert_array_equal(out, _grey3(GREY / np.float32(255)))


def test_grey_with_alpha_keeps_its_alpha(tmp_path):
    # the loader once refused LA ("mixes image sizes [(32, 32)]": 2 channels taken as colour)
    out = read_image(_saved(tmp_path, Image.fromarray(np.dstack([GREY, ALPHA]), "LA"), "la.png"))
    assert out.shape == (3, 4, 4)
    np.testing.assert_array_equal(out[..., :3], _grey3(GREY / np.float32(255)))
    np.testing.assert_array_equal(out[..., 3], ALPHA / np.float32(255))


def test_bilevel_is_black_and_white(tmp_path):
    bits = GREY > 100
    out = read_image(_saved(tmp_path, Image.fromarray(bits).convert("1"), "b.png"))
    np.testing.assert_array_equal(out, _grey3(bits.astype(np.float32)))


def _palette_image() -> Image.Image:
    """Indices 0..2 (near black as values) over a palette of bright colours."""
    im = Image.new("P", (4, 3))
    im.putpalette([250, 10, 10, 10, 250, 10, 10, 10, 250])
    im.putdata([0, 1, 2, 1, 2, 0, 0, 0, 1, 1, 2, 2])
    return im


PALETTE = np.array([[250, 10, 10], [10, 250, 10], [10, 10, 250]], np.float32) / 255
INDICES = np.array([0, 1, 2, 1, 2, 0, 0, 0, 1, 1, 2, 2]).reshape(3, 4)


def test_palette_reads_its_colours_not_its_indices(tmp_path):
    out = read_image(_saved(tmp_path, _palette_image(), "p.png"))
    assert out.shape == (3, 4, 3)  # no transparency in the palette: no alpha
    np.testing.assert_allclose(out, PALETTE[INDICES], atol=1e-7)


def test_palette_with_transparency_gives_alpha(tmp_path):
    im = _palette_image()
    out = read_image(_saved(tmp_path, im, "pt.png", transparency=2))  # index 2 fully transparent
    assert out.shape == (3, 4, 4)
    np.testing.assert_allclose(out[..., :3], PALETTE[INDICES], atol=1e-7)
    np.testing.assert_array_equal(out[..., 3], (INDICES != 2).astype(np.float32))


def test_palette_with_alpha_band():
    im = _palette_image().convert("PA")  # PIL writes no PA files: the in-memory image
    im.putalpha(Image.fromarray(ALPHA, "L"))
    out = image_from_pil(im, "pa")
    np.testing.assert_allclose(out[..., :3], PALETTE[INDICES], atol=1e-7)
    np.testing.assert_array_equal(out[..., 3], ALPHA / np.float32(255))


def test_cmyk_jpeg_is_rgb_without_alpha(tmp_path):
    # the black channel once became alpha: a fully transparent view
    blocks = [(0, 255, 255, 0), (0, 0, 0, 128)]  # red; 50% black. One colour per 8x8 JPEG block
    im = Image.new("CMYK", (16, 8))
    for k, colour in enumerate(blocks):
        im.paste(colour, (8 * k, 0, 8 * k + 8, 8))
    out = read_image(_saved(tmp_path, im, "c.jpg", quality=100))
    assert out.shape == (8, 16, 3)
    np.testing.assert_allclose(
        out[:, :8], np.broadcast_to([1.0, 0.0, 0.0], (8, 8, 3)), atol=3 / 255
    )
    np.testing.assert_allclose(
        out[:, 8:], np.full((8, 8, 3), 127 / 255), atol=3 / 255
    )  # (1 - C)(1 - K)


def test_ycbcr_is_converted_to_rgb():
    im = Image.fromarray(RGB, "RGB").convert("YCbCr")
    np.testing.assert_allclose(image_from_pil(im, "ycc"), RGB / 255.0, atol=3 / 255)


@pytest.mark.parametrize("mode", ["RGBa", "La"])
def test_premultiplied_modes_come_out_straight(mode):
    colour, a = (200, 100, 50), 128
    if mode == "RGBa":
        im = Image.new("RGBa", (4, 3), tuple(round(c * a / 255) for c in colour) + (a,))
        expect = np.array(colour) / 255.0
    else:
        im = Image.new("La", (4, 3), (round(200 * a / 255), a))
        expect = np.full(3, 200 / 255.0)
    out = image_from_pil(im, mode)
    assert out.shape == (3, 4, 4)
    np.testing.assert_allclose(out[..., :3], np.broadcast_to(expect, (3, 4, 3)), atol=1 / 255)
    np.testing.assert_allclose(out[..., 3], a / 255.0)


def test_16_bit_grey_png_uses_all_16_bits(tmp_path):
    g = np.array([[0, 1, 257, 65535], [300, 1000, 40000, 65534], [2, 3, 4, 5]], np.uint16)
    path = _saved(tmp_path, Image.fromarray(g), "g16.png")
    with Image.open(path) as im:
        assert im.mode == "I;16"
    np.testing.assert_array_equal(read_image(path), _grey3(g / np.float32(65535)))


def test_16_bit_colour_png_falls_back_to_8_bits_with_a_warning(tmp_path, caplog):
    # PIL decodes 16-bit colour PNGs with 8 bits per channel (no 16-bit reader in the environment)
    v = (np.arange(36, dtype=np.uint32).reshape(3, 4, 3) * 1800 + 7).astype(np.uint16)
    rgba = np.concatenate([v, np.full((3, 4, 1), 40000, np.uint16)], -1)
    with caplog.at_level(logging.WARNING, logger="pipeline.core.imageio"):
        out3 = read_image(_png16(tmp_path / "rgb16.png", v))
        out4 = read_image(_png16(tmp_path / "rgba16.png", rgba))
    np.testing.assert_allclose(out3, v / 65535.0, atol=1 / 255)
    np.testing.assert_allclose(out4, rgba / 65535.0, atol=1 / 255)
    warnings = [r for r in caplog.records if "16-bit" in r.getMessage()]
    assert len(warnings) == 1 and "rgb16.png" in warnings[0].getMessage()  # one warning per folder


def test_16_bit_grey_alpha_png_keeps_grey_and_alpha(tmp_path):
    g = np.array([[0, 20000, 40000, 65535]] * 3, np.uint16)
    la = np.stack([g, np.full_like(g, 65535)], -1)
    out = read_image(_png16(tmp_path / "la16.png", la))
    np.testing.assert_allclose(out[..., :3], _grey3(g / 65535.0), atol=1 / 255)
    np.testing.assert_allclose(out[..., 3], 1.0)


def test_32_bit_integer_grey_is_scaled_by_its_bit_depth(tmp_path):
    v = np.array([[0, 1000, 2**31 - 1, 5]], np.int32)
    path = _saved(tmp_path, Image.fromarray(v, "I"), "i.tif")  # PIL's raw mode I;32S: signed 32-bit
    np.testing.assert_allclose(read_image(path), _grey3(v / (2**31 - 1)), rtol=1e-6)


def test_negative_integer_grey_is_refused(tmp_path):
    path = _saved(tmp_path, Image.fromarray(np.array([[0, -5]], np.int32), "I"), "neg.tif")
    with pytest.raises(ImageError, match=r"neg\.tif: .*negative values"):
        read_image(path)


def test_float_grey_is_taken_as_stored_and_must_be_finite(tmp_path):
    v = np.array([[0.0, 0.25, 1.5, -0.5]], np.float32)
    np.testing.assert_array_equal(
        read_image(_saved(tmp_path, Image.fromarray(v, "F"), "f.tif")), _grey3(v)
    )
    bad = _saved(tmp_path, Image.fromarray(np.array([[0.0, np.nan]], np.float32), "F"), "nan.tif")
    with pytest.raises(
        ImageError, match=r"nan\.tif: float grey image \(PIL mode 'F'\) has 1 non-finite"
    ):
        read_image(bad)


def test_unsupported_modes_are_refused_with_file_and_mode(tmp_path):
    lab = _saved(tmp_path, Image.new("LAB", (4, 3)), "lab.tif")
    with pytest.raises(ImageError, match=r"lab\.tif: image mode 'LAB' is not supported"):
        read_image(lab)
    with pytest.raises(ImageError, match=r"in-memory: image mode 'HSV' is not supported"):
        image_from_pil(Image.new("HSV", (4, 3)), "in-memory")


def test_files_that_are_not_images_name_the_file(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match=r"junk\.png: unreadable image"):
        read_image(tmp_path / "junk.png")
    with pytest.raises(ImageError, match=r"gone\.png: image not found"):
        read_image(tmp_path / "gone.png")


@pytest.mark.parametrize("ext, keep", [(".png", 60), (".jpg", 300)])
def test_truncated_files_name_the_file(tmp_path, ext, keep):
    full = _saved(tmp_path, Image.fromarray(np.tile(RGB, (16, 16, 1))), "full" + ext)
    cut = tmp_path / ("cut" + ext)
    cut.write_bytes(full.read_bytes()[:keep])
    with pytest.raises(ImageError, match=rf"cut\{ext}: unreadable image: .*truncated or corrupt"):
        read_image(cut)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_is_applied_as_pil_displays_it(tmp_path, orientation):
    exif = Image.Exif()
    exif[0x0112] = orientation  # 6: "rotate 90 degrees clockwise to display"
    path = _saved(tmp_path, Image.fromarray(RGB), "o.png", exif=exif.tobytes())
    shown = np.asarray(ImageOps.exif_transpose(Image.open(path))) / np.float32(255)
    np.testing.assert_array_equal(read_image(path), shown)
    np.testing.assert_array_equal(read_image(path, upright=False), RGB / np.float32(255))
    head = read_image_header(path)
    assert (head.width, head.height) == (shown.shape[1], shown.shape[0])
    assert (head.stored_width, head.stored_height) == (RGB.shape[1], RGB.shape[0])


def test_max_side_decodes_small_and_upright(tmp_path):
    big = np.tile(RGB, (100, 100, 1))  # [300, 400, 3]
    exif = Image.Exif()
    exif[0x0112] = 6
    for ext in (".png", ".jpg"):
        path = _saved(tmp_path, Image.fromarray(big), "b" + ext, exif=exif.tobytes())
        small = read_image(path, max_side=100)
        assert small.shape == (100, 75, 3)  # upright: 300 wide, 400 high -> 75 x 100
        full = read_image(path)
        # an area filter keeps the mean
        np.testing.assert_allclose(small.mean((0, 1)), full.mean((0, 1)), atol=0.02)


def test_exif_camera_and_focal_from_the_35mm_equivalent(tmp_path):
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "Maker", "Cam 1"
    exif.get_ifd(0x8769).update({0x920A: 4.0, 0xA405: 28})
    path = _saved(tmp_path, Image.fromarray(np.tile(RGB, (10, 10, 1))), "e.jpg", exif=exif)
    head = read_image_header(path)
    assert (head.make, head.model, head.focal_mm, head.focal_35mm) == ("Maker", "Cam 1", 4.0, 28)
    # 28 mm on a 43.27 mm diagonal, over the 40 x 30 image's 50-pixel diagonal
    assert head.focal_px() == pytest.approx(28 / 43.2666 * 50, rel=1e-4)
    assert read_image_header(_saved(tmp_path, Image.fromarray(RGB), "n.png")).focal_px() is None


def _blender_dataset(root: Path, images: list[Image.Image]) -> Path:
    """The NeRF-synthetic layout (transforms_train.json, ./train/r_k.png) with the given images."""
    (root / "train").mkdir(parents=True)
    frames = []
    for k, im in enumerate(images):
        im.save(root / "train" / f"r_{k}.png")
        pose = look_at_opengl([4.0 * np.cos(k), 4.0 * np.sin(k), 1.0], [0.0, 0.0, 0.0])
        frames.append(
            {"file_path": f"./train/r_{k}", "rotation": 0.0, "transform_matrix": pose.tolist()}
        )
    meta = {"camera_angle_x": 0.69, "aabb": [[-1, -1, -1], [1, 1, 1]], "frames": frames}
    (root / "transforms_train.json").write_text(json.dumps(meta))
    return root


def test_loader_reads_palette_and_grey_alpha_views(tmp_path):
    palette = _palette_image()
    palette.info["transparency"] = 2
    la = Image.fromarray(np.dstack([GREY, ALPHA]), "LA")
    data = load_dataset(
        _blender_dataset(tmp_path / "ds", [palette, la]), DataConfig(), splits=("train",)
    )
    train = data.splits["train"]
    assert (
        data.has_alpha and data.background == (1.0, 1.0, 1.0) and train.images.shape == (2, 3, 4, 3)
    )
    a0 = (INDICES != 2).astype(np.float32)
    a1 = ALPHA / np.float32(255)
    np.testing.assert_allclose(train.alphas, np.stack([a0, a1]))
    expect0 = linear_from_srgb(PALETTE[INDICES]) * a0[..., None] + (1 - a0[..., None])
    expect1 = linear_from_srgb(_grey3(GREY / 255.0)) * a1[..., None] + (1 - a1[..., None])
    np.testing.assert_allclose(train.images, np.stack([expect0, expect1]), atol=1e-6)


def test_loader_names_the_file_of_an_unreadable_view(tmp_path):
    root = _blender_dataset(tmp_path / "ds", [Image.fromarray(RGB), Image.fromarray(RGB)])
    (root / "train" / "r_1.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DatasetError, match=r"r_1\.png: unreadable image"):
        load_dataset(root, DataConfig(), splits=("train",))
