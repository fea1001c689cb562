"""Image files: sRGB transfer function, 8-bit PNG, multi-channel OpenEXR (via the OpenEXR package).

Arrays are ``[h, w, c]`` float32, linear unless the name says ``_srgb``. EXR colour is linear and
premultiplied by alpha (the OpenEXR convention); PNGs are sRGB-encoded with *straight* alpha.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import NerflabError
from .fsutil import atomic_path


class ImageError(NerflabError, ValueError):
    """An image file is missing or cannot be decoded as the data it should hold."""


def srgb_from_linear(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of linear values (clipped to [0, 1])."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def linear_from_srgb(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_from_linear` for values in [0, 1]."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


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


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write ``[h, w]``, ``[h, w, 3]`` or ``[h, w, 4]`` values in [0, 1] (already encoded) as 8-bit PNG."""
    from PIL import Image

    path = Path(path)
    a = _quantize8(img)
    with atomic_path(path) as tmp:
        Image.fromarray(a).save(tmp, format="PNG")


def write_srgb_png(path: str | Path, rgba_linear_premult: np.ndarray) -> None:
    """Linear premultiplied RGBA -> sRGB PNG with straight alpha."""
    s = straight_from_premultiplied(rgba_linear_premult)
    write_png(path, np.concatenate([srgb_from_linear(s[..., :3]), s[..., 3:4]], -1))


def read_png(path: str | Path) -> np.ndarray:
    """8/16-bit PNG (or JPEG) -> float32 in [0, 1], ``[h, w, c]`` (grey images get c = 1)."""
    from PIL import Image

    with Image.open(path) as im:
        a = np.asarray(im)
    if a.dtype == np.uint16 or (a.dtype == np.int32 and a.max() > 255):
        f = a.astype(np.float32) / 65535.0
    else:
        f = a.astype(np.float32) / 255.0
    return f[..., None] if f.ndim == 2 else f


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
    img = read_png(path)
    rgb = img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, -1)
    return linear_from_srgb(rgb).astype(np.float32)
