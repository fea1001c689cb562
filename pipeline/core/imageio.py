"""Image files: sRGB transfer function, 8-bit PNG, multi-channel OpenEXR (via the OpenEXR package).

Arrays are ``[h, w, c]`` float32, linear unless the name says ``_srgb``. EXR colour is linear and
premultiplied by alpha (the OpenEXR convention); PNGs are sRGB-encoded with *straight* alpha.

Reading: every PNG/JPEG (any file PIL decodes) goes through :func:`read_image`, the one place
nerflab decodes such images. Each PIL mode maps to float32 ``[h, w, 3]`` (no alpha) or
``[h, w, 4]`` (straight alpha) by one rule per mode (the table in :func:`image_from_pil`). Values
are the stored code values scaled to [0, 1]: no transfer function (8/16-bit images are
conventionally sRGB-encoded, the caller decodes them), no colour management (an embedded ICC
profile is ignored). The EXIF orientation is applied (pixels upright, as the photo is viewed) unless
the caller asks for the stored order (a foreign dataset whose cameras were computed in it).
:func:`read_image_header` gives the upright size and the EXIF camera without decoding; with
``max_side`` the image is decoded at most that many pixels on its longer side (JPEG's DCT
scaling, then an area filter: a 50-megapixel photo never lives in memory at full size). Only the
first frame of a multi-frame file (MPO, APNG, GIF, TIFF pages) is read. A file that is missing,
not an image, truncated or corrupt raises :class:`ImageError` naming the file.
:func:`read_image_linear` reads a texture or environment image as linear RGB; :func:`write_exr` /
:func:`read_exr` handle EXR.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import atomic_path

log = logging.getLogger(__name__)


class ImageError(NerflabError, ValueError):
    """An image file is missing or cannot be decoded as the data it should hold."""


def srgb_from_linear(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of linear values (clipped to [0, 1])."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def linear_from_srgb(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_from_linear` for values in [0, 1]; float32 in float32 (within 4e-7
    of float64, 3x faster on a photo), anything else in float64."""
    dt = np.float32 if np.asarray(x).dtype == np.float32 else np.float64
    x = np.clip(np.asarray(x, dt), 0.0, 1.0)
    return np.where(x <= 0.04045, x / dt(12.92), np.power((x + dt(0.055)) / dt(1.055), dt(2.4)))


def straight_from_premultiplied(rgba: np.ndarray) -> np.ndarray:
    """Divide colour by alpha where alpha > 0 (0 elsewhere). ``[h, w, 4]`` -> ``[h, w, 4]``."""
    rgb, a = rgba[..., :3], rgba[..., 3:4]
    safe = np.where(a > 1e-8, a, 1.0)
    out = np.concatenate([np.where(a > 1e-8, rgb / safe, 0.0), a], -1)
    return out.astype(np.float32)


def composite_over(rgba_premult: np.ndarray, background) -> np.ndarray:
    """Linear premultiplied RGBA over a constant linear background colour -> ``[h, w, 3]``."""
    bg = np.broadcast_to(np.asarray(background, np.float32), (3,))
    return (rgba_premult[..., :3] + (1.0 - rgba_premult[..., 3:4]) * bg).astype(np.float32)


def _quantize8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(x) * 255.0), 0, 255).astype(np.uint8)


def write_png(path: str | Path, img: np.ndarray, compress_level: int = 6) -> None:
    """Write ``[h, w]``, ``[h, w, 3]`` or ``[h, w, 4]`` values in [0, 1] (already encoded) as 8-bit
    PNG; ``compress_level`` 0-9 (zlib's; 1 writes a 2 MP photo about 4x faster than 6, 15-20 %
    larger, the same pixels)."""
    from PIL import Image

    path = Path(path)
    a = _quantize8(img)
    with atomic_path(path) as tmp:
        Image.fromarray(a).save(tmp, format="PNG", compress_level=compress_level)


def write_srgb_png(path: str | Path, rgba_linear_premult: np.ndarray) -> None:
    """Linear premultiplied RGBA -> sRGB PNG with straight alpha."""
    s = straight_from_premultiplied(rgba_linear_premult)
    write_png(path, np.concatenate([srgb_from_linear(s[..., :3]), s[..., 3:4]], -1))


_EXIF_ORIENTATION = 0x0112  # EXIF tag: 1 upright, 2-8 mirrored and/or rotated
# (reason, folder) pairs already logged (one warning per folder)
_warned: set[tuple[str, str]] = set()


def _warn_once_per_folder(reason: str, path: Path, message: str) -> None:
    key = (reason, str(path.parent))
    if key not in _warned:
        _warned.add(key)
        log.warning("%s (further files in %s are not reported)", message, path.parent)


def _raw_mode(im) -> str | None:
    """The decoder's raw mode of an unloaded PIL image (``"RGB;16B"`` for a 16-bit PNG), else
    None."""
    tile = getattr(im, "tile", None) or []
    if not tile:
        return None
    args = tile[0].args
    return (
        args if isinstance(args, str) else (args[0] if args and isinstance(args[0], str) else None)
    )


def _grey(g: np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
    """``[h, w]`` grey (and alpha) -> ``[h, w, 3]`` (or ``[h, w, 4]``) with 3 equal colour
    channels."""
    grey = np.repeat(np.asarray(g, np.float32)[..., None], 3, -1)
    return (
        grey
        if alpha is None
        else np.concatenate([grey, np.asarray(alpha, np.float32)[..., None]], -1)
    )


def _unit8(a) -> np.ndarray:
    return np.asarray(a, np.float32) / 255.0


def _from_8bit(im, where: str, raw: str | None) -> np.ndarray:
    if raw is not None and ";16" in raw:  # PIL keeps the high byte of each 16-bit sample
        _warn_once_per_folder(
            "16-bit",
            Path(where),
            f"{where}: 16-bit-per-channel colour PNG decoded with "
            "8 bits per channel (PIL keeps only the high byte; error < 1/255)",
        )
    return _unit8(im)


def _from_convert(target: str):
    def convert(im, where: str, raw: str | None) -> np.ndarray:
        return _unit8(im.convert(target))

    return convert


def _from_palette(im, where: str, raw: str | None) -> np.ndarray:
    return _unit8(im.convert("RGBA" if im.mode == "PA" or im.has_transparency_data else "RGB"))


def _from_l(im, where: str, raw: str | None) -> np.ndarray:
    return _grey(_unit8(im))


def _from_la(im, where: str, raw: str | None) -> np.ndarray:
    la = _unit8(im)
    return _grey(la[..., 0], la[..., 1])


def _from_bilevel(im, where: str, raw: str | None) -> np.ndarray:
    return _grey(np.asarray(im, bool))


def _from_premultiplied(im, where: str, raw: str | None) -> np.ndarray:
    a = _unit8(im)
    rgba = a if im.mode == "RGBa" else _grey(a[..., 0], a[..., 1])
    return straight_from_premultiplied(rgba)


def _from_16bit(im, where: str, raw: str | None) -> np.ndarray:
    return _grey(np.asarray(im, np.float32) / 65535.0)


def _integer_grey_max(raw: str | None) -> float:
    """The largest code value of an ``I`` image whose decoder raw mode is ``raw`` (its true bit
    depth)."""
    signed = raw is None or raw == "I" or raw.endswith("S")  # PIL's own "I" is signed 32-bit
    bits = (
        16 if raw is not None and ";16" in raw else (8 if raw is not None and ";8" in raw else 32)
    )
    return float(2 ** (bits - 1) - 1 if signed else 2**bits - 1)


def _from_int32(im, where: str, raw: str | None) -> np.ndarray:
    v = np.asarray(im, np.int64)
    if v.size and v.min() < 0:
        raise ImageError(
            f"{where}: integer grey image (PIL mode 'I') has negative values "
            f"(min {int(v.min())}); grey levels must be >= 0"
        )
    return _grey((v / _integer_grey_max(raw)).astype(np.float32))


def _from_float(im, where: str, raw: str | None) -> np.ndarray:
    v = np.asarray(im, np.float32)
    if not np.isfinite(v).all():
        raise ImageError(
            f"{where}: float grey image (PIL mode 'F') has {int((~np.isfinite(v)).sum())} "
            "non-finite values (NaN or inf)"
        )
    return _grey(v)


# PIL mode -> decoder (the table in image_from_pil's docstring)
_DECODERS = {
    "RGB": _from_8bit,
    "RGBA": _from_8bit,
    "RGBX": _from_convert("RGB"),
    "YCbCr": _from_convert("RGB"),
    "CMYK": _from_convert("RGB"),
    "L": _from_l,
    "LA": _from_la,
    "1": _from_bilevel,
    "P": _from_palette,
    "PA": _from_palette,
    "La": _from_premultiplied,
    "RGBa": _from_premultiplied,
    "I;16": _from_16bit,
    "I;16L": _from_16bit,
    "I;16B": _from_16bit,
    "I;16N": _from_16bit,
    "I": _from_int32,
    "F": _from_float,
}


def image_from_pil(im, where: str, raw_mode: str | None = None) -> np.ndarray:
    """A PIL image of any supported mode -> float32 ``[h, w, 3]`` or ``[h, w, 4]`` (straight alpha).

    One rule per mode; values are code values scaled to [0, 1] (no transfer function):

    ================================  ============================================================
    PIL mode                          rule
    ================================  ============================================================
    ``RGB``                           ``v / 255``; a 16-bit PNG is decoded by PIL with 8 bits per
                                      channel (its high byte, error < 1/255), logging a warning
    ``RGBA``                          ``v / 255``, alpha straight (16-bit PNG: as ``RGB``)
    ``RGBX``, ``YCbCr``               PIL's ``convert("RGB")`` (padding dropped; JPEG's BT.601
                                      matrix)
    ``CMYK``                          PIL's ``convert("RGB")``: ``R = (1 - C)(1 - K)``, ... (Adobe
                                      inverted JPEGs handled by PIL); no alpha, K is never alpha
    ``L``                             grey ``v / 255`` copied to 3 equal channels
    ``LA``                            grey as ``L`` plus straight alpha ``a / 255`` (16-bit PNG:
                                      PIL opens it as ``RGBA``, see above)
    ``1`` (bilevel)                   black 0.0 / white 1.0, 3 equal channels
    ``P`` (palette)                   the palette colours, never the indices: ``convert("RGBA")``
                                      when the palette carries transparency (tRNS), else
                                      ``convert("RGB")``
    ``PA`` (palette + alpha)          ``convert("RGBA")``
    ``La``, ``RGBa`` (premultiplied)  divided by alpha (:func:`straight_from_premultiplied`),
                                      alpha kept
    ``I;16``, ``I;16L/B/N``           16-bit grey ``v / 65535``, 3 equal channels
    ``I`` (32-bit integer grey)       scaled by the file's true bit depth (PIL's raw mode): 16-bit
                                      ``v / 65535`` (signed: ``/ 32767``), 32-bit
                                      ``v / (2**32 - 1)`` (signed: ``/ (2**31 - 1)``); negative
                                      values are refused
    ``F`` (float grey)                values as stored (no scaling), 3 equal channels; must be
                                      finite
    anything else (``HSV``,           refused (:class:`ImageError` naming the file and the mode):
    ``LAB``, ...)                     it has no defined sRGB value without colour management
    ================================  ============================================================

    Args:
        im: a ``PIL.Image.Image``.
        where: the file it came from, for messages.
        raw_mode: the decoder's raw mode (``"RGB;16B"``, ``"I;32S"``), read from ``im.tile`` before
            the image is loaded; it gives the true bit depth of ``I`` images (None: PIL's own signed
            32-bit) and tells 16-bit colour PNGs apart.
    Raises:
        ImageError: a mode without a defined RGB value (HSV, LAB, ...), or values that no image has.
    """
    decode = _DECODERS.get(im.mode)
    if decode is None:
        raise ImageError(
            f"{where}: image mode {im.mode!r} is not supported (supported: "
            f"{', '.join(sorted(_DECODERS))}); save the image as RGB, RGBA or grey PNG"
        )
    out = decode(im, where, raw_mode)
    assert out.ndim == 3 and out.shape[-1] in (3, 4), (im.mode, out.shape)
    return out.astype(np.float32, copy=False)


_EXIF_ERRORS = (
    OSError,
    SyntaxError,
    ValueError,
    TypeError,
    KeyError,
    ZeroDivisionError,
    struct.error,
)
_EXIF_IFD = 0x8769  # the Exif sub-IFD (camera settings)
_MAKE, _MODEL = 0x010F, 0x0110
_FOCAL_MM, _FOCAL_35MM = 0x920A, 0xA405
_TRANSPOSED = (5, 6, 7, 8)  # orientations that swap width and height
FULL_FRAME_DIAGONAL_MM = 43.2666  # the diagonal of a 36 x 24 mm frame


def _orientation(im) -> int:
    """The EXIF orientation tag (1 = upright, also when absent, unreadable or out of 1..8)."""
    try:
        o = int(im.getexif().get(_EXIF_ORIENTATION, 1))
    except _EXIF_ERRORS:
        return 1  # a broken EXIF block does not make the pixels unreadable
    return o if 1 <= o <= 8 else 1


class ImageHeader(NamedTuple):
    """What a photo's header says, read without decoding its pixels."""

    width: int  # upright (EXIF orientation applied), pixels
    height: int
    stored_width: int  # in stored order
    stored_height: int
    orientation: int  # EXIF orientation, 1..8 (1: upright)
    make: str  # EXIF camera maker and model ("" when absent)
    model: str
    focal_mm: float | None  # EXIF focal length, millimetres
    focal_35mm: float | None  # EXIF 35 mm-equivalent focal length, millimetres

    @property
    def camera_key(self) -> tuple:
        """Images that share this key share a camera (COLMAP's rule: size and EXIF camera)."""
        return (self.width, self.height, self.make, self.model, self.focal_mm)

    def focal_px(self) -> float | None:
        """The focal length in pixels from the 35 mm equivalent (defined on the diagonal: 43.27 mm
        of a 36 x 24 mm frame), or None when the header has none."""
        if not self.focal_35mm:
            return None
        return self.focal_35mm / FULL_FRAME_DIAGONAL_MM * float(np.hypot(self.width, self.height))


def _positive(x) -> float | None:
    try:
        v = float(x)
    except _EXIF_ERRORS:
        return None
    return v if v > 0 and v == v and v != float("inf") else None


def _exif_camera(im) -> tuple[str, str, float | None, float | None]:
    try:
        exif = im.getexif()
        sub = exif.get_ifd(_EXIF_IFD)
        make, model = (str(exif.get(t, "")).strip("\x00 ") for t in (_MAKE, _MODEL))
        return make, model, _positive(sub.get(_FOCAL_MM)), _positive(sub.get(_FOCAL_35MM))
    except _EXIF_ERRORS:
        return "", "", None, None


def read_image_header(path: str | Path) -> ImageHeader:
    """The size (upright and stored), EXIF orientation and EXIF camera of an image file.

    Raises:
        ImageError: the file is missing or not an image PIL knows; the message names the file.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            o = _orientation(im)
            w, h = im.size
            make, model, f_mm, f35 = _exif_camera(im)
    except UnidentifiedImageError:
        raise _not_an_image(path) from None
    except (OSError, SyntaxError, ValueError) as e:
        raise _corrupt(path, e) from None
    uw, uh = (h, w) if o in _TRANSPOSED else (w, h)
    return ImageHeader(uw, uh, w, h, o, make, model, f_mm, f35)


def working_size(w: int, h: int, max_side: int | None) -> tuple[int, int]:
    """``(w, h)`` scaled so that the longer side is at most ``max_side`` (unchanged when it is
    already, or when ``max_side`` is None)."""
    if not max_side or max(w, h) <= max_side:
        return w, h
    s = max_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def resize_area(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """``[H, W, c]`` float32 -> ``[h, w, c]``, area-averaged (each channel through PIL's box
    filter; no ringing, no new extremes)."""
    from PIL import Image

    if img.shape[1] == w and img.shape[0] == h:
        return img
    chans = [
        np.asarray(Image.fromarray(np.ascontiguousarray(img[..., c])).resize((w, h), Image.BOX))
        for c in range(img.shape[-1])
    ]
    return np.stack(chans, -1).astype(np.float32, copy=False)


def read_image(path: str | Path, max_side: int | None = None, upright: bool = True) -> np.ndarray:
    """Any PNG/JPEG (any file PIL decodes) -> float32 ``[h, w, 3]`` or ``[h, w, 4]`` (RGBA).

    Values are the stored code values scaled to [0, 1] by one rule per PIL mode (the table in
    :func:`image_from_pil`; ``F`` images as stored); no transfer function, no colour management.
    The EXIF orientation is applied (``upright``; the size is then
    :func:`read_image_header`'s ``width x height``); ``upright=False`` keeps the stored order
    (docs/decisions.md#pipeline-image-reading). With ``max_side``, the image is decoded at
    :func:`working_size` (area-filtered). Only the first frame of a multi-frame file is read.
    This is the one place nerflab decodes such images.

    Example: a palette PNG whose indices are 0 and 1 and whose palette is
    ``[(255, 0, 0), (0, 0, 255)]`` reads as red and blue, never as the near-black ``0/255`` and
    ``1/255``.

    Raises:
        ImageError: the file is missing, not an image, truncated or corrupt, or of an unsupported
            mode; the message names the file.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image not found")
    unreadable = (OSError, SyntaxError, EOFError, ValueError, Image.DecompressionBombError)
    try:
        im = Image.open(path)
    except UnidentifiedImageError:
        raise _not_an_image(path) from None
    except unreadable as e:
        raise _corrupt(path, e) from None
    with im:
        raw = _raw_mode(im)  # before load(), which clears the tile
        orientation = _orientation(im) if upright else 1
        size = working_size(*im.size, max_side)
        if size != im.size and im.format == "JPEG":
            im.draft(im.mode, size)  # DCT scaling: decoded at >= size, 1/2 .. 1/8 of the pixels
        try:
            im.load()
        except unreadable as e:
            raise _corrupt(path, e) from None
        out = image_from_pil(im, str(path), raw)
        if size != (out.shape[1], out.shape[0]):
            out = resize_area(out, *size)
        return oriented(out, orientation)


# EXIF orientation -> (rotations by 90 degrees counter-clockwise after a left-right mirror?)
_ORIENT_OPS = {1: (0, False), 2: (0, True), 3: (2, False), 4: (2, True), 5: (1, True),
               6: (3, False), 7: (3, True), 8: (1, False)}  # fmt: skip


def oriented(img: np.ndarray, orientation: int) -> np.ndarray:
    """``[h, w, c]`` stored pixels -> as viewed (EXIF orientation 1..8 undone)."""
    k, mirror = _ORIENT_OPS[orientation]
    out = img[:, ::-1] if mirror else img
    return np.ascontiguousarray(np.rot90(out, k)) if k or mirror else img


def _not_an_image(path: Path) -> ImageError:
    return ImageError(
        f"{path}: unreadable image: cannot read image data "
        "(not a PNG, JPEG or any other format PIL knows)"
    )


def _corrupt(path: Path, e: Exception) -> ImageError:
    return ImageError(
        f"{path}: unreadable image: cannot read image data, the file is truncated or corrupt ({e})"
    )


def write_exr(path: str | Path, channels: dict[str, np.ndarray]) -> None:
    """Write float32 channels (each ``[h, w]``) to a ZIP-compressed scanline EXR, atomically."""
    import OpenEXR

    path = Path(path)
    data = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        OpenEXR.File(header, data).write(str(tmp))


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """All channels of an EXR as separate float32 ``[h, w]`` arrays keyed by channel name."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}


def read_image_linear(path: str | Path) -> np.ndarray:
    """A texture or environment image as linear float32 RGB ``[h, w, 3]``.

    EXR is taken as linear; 8-bit PNG/JPEG are decoded from sRGB.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image not found")
    if path.suffix.lower() == ".exr":
        ch = read_exr(path)
        try:
            return np.stack([ch["R"], ch["G"], ch["B"]], -1)
        except KeyError:
            raise ImageError(f"{path}: EXR has no R, G, B channels (has {sorted(ch)})") from None
    return linear_from_srgb(read_image(path)[..., :3]).astype(np.float32)
