"""Where a dataset's frames may point: the files a frame names (``file_path``, ``mask_path``, the
depth paths; a COLMAP image's name) stay inside the dataset's root (:func:`check_frame_paths`).

The root is the dataset directory, or for a COLMAP model the images folder the layout found (its
``colmap_images``, which may lie beside the model). The test is on the path as written, joined to
the root and normalised (``a/../b`` is ``b``): an absolute path or one whose ``..`` climbs out of
the root is refused. Symbolic links inside the root are followed as they are: linking images into
a dataset is how a user keeps them elsewhere on purpose. ``DataConfig.allow_outside_root`` turns
the check off.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.core.errors import DatasetError

FRAME_PATH_KEYS = ("file_path", "mask_path", "depth_npy_path", "depth_file_path")


class OutsideRootError(DatasetError):
    """A frame names a file outside the dataset's root; the message names the frame and the path."""


def lies_inside(root: str | Path, name: str) -> bool:
    """Whether ``root / name``, normalised without touching the disk, stays inside ``root``.

    >>> lies_inside("/d", "images/r.png"), lies_inside("/d", "../x.png")
    (True, False)
    >>> lies_inside("/d", "/etc/passwd"), lies_inside("/d", "a/../../x.png")
    (False, False)
    """
    base = os.path.normpath(os.path.abspath(root))
    joined = os.path.normpath(os.path.join(base, name))
    return os.path.commonpath([base, joined]) == base


def image_root(root: Path, meta: dict) -> Path:
    """The folder a dataset's frames must stay in: ``root``, or a COLMAP model's images folder."""
    return Path(meta["colmap_images"]) if "colmap_images" in meta else root


def frame_paths(frame: dict, meta: dict) -> list[tuple[str, str]]:
    """``[(key, path)]`` of the files one frame names, relative to :func:`image_root` (a COLMAP
    frame: its image name; otherwise every string of :data:`FRAME_PATH_KEYS` it holds)."""
    if "colmap_images" in meta:
        return [("image name", frame["colmap_name"])]
    return [(k, frame[k]) for k in FRAME_PATH_KEYS if isinstance(frame.get(k), str)]


def check_frame_paths(
    root: Path, meta: dict, frames: list[dict], labels: list[str], allow_outside: bool = False
) -> None:
    """Refuse a frame that names a file outside :func:`image_root` (see the module docstring).

    Args:
        frames: the frames of one split; ``labels[i]`` names frame ``i`` in messages.
        allow_outside: read such files wherever they are (the check is off).

    Raises:
        OutsideRootError: the first frame that points outside, naming it, the path and the fix.
    """
    if allow_outside:
        return
    base = image_root(root, meta)
    for f, where in zip(frames, labels):
        for key, name in frame_paths(f, meta):
            if not lies_inside(base, name):
                raise OutsideRootError(
                    f"{where}: {key} {name!r} lies outside the dataset's root {base}; copy or "
                    "link the file into it and name it relative to it, or allow images outside "
                    "the dataset root"
                )
