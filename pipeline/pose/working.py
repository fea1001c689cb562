"""The images COLMAP reads, and which of them share a camera.

Upright: a view whose EXIF orientation is not 1 is given to COLMAP (and copied into the output
dataset) as an upright copy, so that the poses, the intrinsics and every reader of the dataset see
the picture as it is viewed. Views that are already upright are read where they lie (hard-linked,
or copied across file systems, when some other view needs a copy: COLMAP reads one folder).

Cameras (COLMAP's rule): views share a camera when they share the upright image size and the EXIF
camera (maker, model, focal length); a phone held upright and sideways gives two cameras. A group's
start focal length is its EXIF 35 mm-equivalent one when the header has it
(:meth:`pipeline.core.imageio.ImageHeader.focal_px`), else COLMAP's guess (1.2 times the longer
side); the choice is recorded per group.

Working size: SIFT runs on each image scaled to at most ``max_side`` pixels (COLMAP's
``max_image_size``; keypoints and intrinsics stay in full-resolution pixels).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.imageio import ImageHeader, read_image, write_png

UPRIGHT_JPEG_QUALITY = 95  # an upright copy of a rotated JPEG is written at this quality (4:4:4)
# zlib level of the PNGs the stage writes from photos (upright and resampled copies), read once or
# twice: level 1 writes a 1080x1920 photo in 0.23 s against 0.9 s at PIL's default 6, 18 % larger
COPY_PNG_LEVEL = 1


@dataclass(frozen=True)
class CameraGroup:
    """Views that share one camera."""

    names: tuple[str, ...]  # the views' COLMAP names, in input order
    width: int  # upright image size, pixels
    height: int
    make: str  # EXIF maker and model ("" when absent)
    model: str
    focal_px: float | None  # start focal length from EXIF, pixels (None: COLMAP guesses)

    def record(self) -> dict:
        """The group as pose_report.json ``cameras`` lists it."""
        return {
            "views": len(self.names),
            "size": [self.width, self.height],
            "exif_camera": f"{self.make} {self.model}".strip() or None,
            "start_focal_px": self.focal_px,
            "start_focal_from": "exif 35 mm equivalent" if self.focal_px else "colmap guess",
        }


def camera_groups(headers: dict[str, ImageHeader]) -> list[CameraGroup]:
    """Views grouped into cameras by :attr:`ImageHeader.camera_key`, largest group first (input
    order among equals)."""
    by_key: dict[tuple, list[str]] = {}
    for name, head in headers.items():
        by_key.setdefault(head.camera_key, []).append(name)
    groups = []
    for names in by_key.values():
        head = headers[names[0]]
        groups.append(
            CameraGroup(
                tuple(names), head.width, head.height, head.make, head.model, head.focal_px()
            )
        )
    return sorted(groups, key=lambda g: -len(g.names))


def needs_upright_copy(head: ImageHeader) -> bool:
    return head.orientation != 1


def write_upright(src: Path, dst: Path) -> None:
    """An upright copy of ``src`` at full size: JPEG stays JPEG (quality 95, no chroma
    subsampling, no orientation tag), anything else becomes the same pixels as PNG bytes under
    ``dst``'s name."""
    from PIL import Image

    img = read_image(src)  # [h, w, c] upright, code values in [0, 1]
    if src.suffix.lower() in (".jpg", ".jpeg") and img.shape[-1] == 3:
        u8 = (img * 255.0 + 0.5).clip(0, 255).astype("uint8")
        Image.fromarray(u8).save(dst, "JPEG", quality=UPRIGHT_JPEG_QUALITY, subsampling=0)
    else:
        write_png(dst, img, compress_level=COPY_PNG_LEVEL)


def working_folder(
    sources: dict[str, Path], headers: dict[str, ImageHeader], folder: Path
) -> tuple[Path, dict[str, Path]]:
    """The one folder COLMAP reads (name -> file ``sources``) and the upright copies written.

    When every view is upright and all lie in one folder, that folder, unchanged. Otherwise
    ``folder`` gets an upright copy of each rotated view and a link (or copy) of each other one.
    Returns the folder and ``{name: upright copy}``.
    """
    rotated = [n for n in sources if needs_upright_copy(headers[n])]
    parents = {p.parent for p in sources.values()}
    if not rotated and len(parents) == 1:
        return next(iter(parents)), {}
    folder.mkdir(parents=True, exist_ok=True)
    copies = {}
    for name, src in sources.items():
        dst = folder / name
        if name in rotated:
            write_upright(src, dst)
            copies[name] = dst
        else:
            _link_or_copy(src, dst)
    return folder, copies


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
