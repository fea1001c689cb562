"""Datasets given as a COLMAP sparse model (``cameras`` and ``images`` ``.bin``/``.txt``, in the
folder itself, ``sparse/0``, ``colmap/sparse/0`` or ``sparse``) beside an images folder.

Frames get per-frame intrinsics and distortion and OpenGL poses; splits come from
``train_list.txt`` / ``val_list.txt`` (or ``validation_list.txt``) / ``test_list.txt`` where
they exist (nerfstudio's convention), else every 8th image is held out.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.core.colmap_io import ColmapFormatError, model_files, read_model
from pipeline.core.conventions import holdout_split, opengl_from_opencv
from pipeline.core.distortion import CameraError, Distortion
from pipeline.core.errors import DatasetError


def read_colmap(root: Path) -> tuple[str, dict, dict[str, list[dict]]] | None:
    """The COLMAP layout of ``root`` (None: no model in any of :data:`COLMAP_MODEL_DIRS`)."""
    found = colmap_dirs(root)
    return None if found is None else ("colmap", *_colmap_frames(root, *found))


COLMAP_MODEL_DIRS = (".", "sparse/0", "colmap/sparse/0", "sparse")
COLMAP_IMAGE_DIRS = ("images", "../images", "../../images", "../../../images")
SPLIT_FILES = {
    "train": ("train_list.txt",),
    "val": ("val_list.txt", "validation_list.txt"),
    "test": ("test_list.txt",),
}


def colmap_dirs(root: Path) -> tuple[Path, Path] | None:
    """``(model_dir, image_dir)`` of a COLMAP model under ``root`` (:func:`load_dataset`, layout 4),
    or None."""
    model_dir = next(
        (root / d for d in COLMAP_MODEL_DIRS if model_files(root / d) is not None), None
    )
    if model_dir is None:
        return None
    for d in COLMAP_IMAGE_DIRS:
        if (model_dir / d).is_dir():
            return model_dir, (model_dir / d).resolve()
    for d in COLMAP_IMAGE_DIRS:
        if (root / d).is_dir():
            return model_dir, (root / d).resolve()
    raise DatasetError(
        f"{model_dir}: a COLMAP model but no images folder ({', '.join(COLMAP_IMAGE_DIRS)} of it)"
    )


def _colmap_split_lists(places: list[Path]) -> dict[str, set[str]] | None:
    for d in places:
        found = {
            s: next((d / n for n in names if (d / n).is_file()), None)
            for s, names in SPLIT_FILES.items()
        }
        if any(found.values()):
            return {s: set(p.read_text().split()) if p else set() for s, p in found.items()}
    return None


def _colmap_frames(
    root: Path, model_dir: Path, image_dir: Path
) -> tuple[dict, dict[str, list[dict]]]:
    """A COLMAP model as transforms.json frames (per-frame intrinsics and distortion, OpenGL
    poses)."""
    ext = model_files(model_dir)
    try:
        model = read_model(model_dir, points=False)
    except ColmapFormatError as e:
        raise DatasetError(str(e)) from e
    images = sorted(model.images.values(), key=lambda im: im.name)
    if not images:
        raise DatasetError(f"{model_dir / f'images.{ext}'}: the model has no registered image")
    frames = []
    for im in images:
        c = model.cameras[im.camera_id]
        try:
            dist = Distortion.from_colmap(c.model, c.params)
        except CameraError as e:
            raise DatasetError(f"{model_dir / f'cameras.{ext}'}: camera {c.id}: {e}") from e
        p = c.params
        fx, fy, cx, cy = (
            (p[0], p[0], p[1], p[2])
            if c.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
            else (p[0], p[1], p[2], p[3])
        )
        frames.append(
            {
                "file_path": _relative(image_dir / im.name, root),
                "colmap_name": im.name,
                "transform_matrix": opengl_from_opencv(im.world_from_cam).tolist(),
                "camera_model": c.model,
                "fl_x": fx,
                "fl_y": fy,
                "cx": cx,
                "cy": cy,
                "w": c.width,
                "h": c.height,
                **dist.as_json(),
            }
        )
    meta = {"colmap_model": str(model_dir), "colmap_images": str(image_dir), "frames": frames}
    lists = _colmap_split_lists([model_dir, image_dir.parent, root])
    if lists is not None:
        out = {s: [f for f in frames if f["colmap_name"] in names] for s, names in lists.items()}
    else:
        split_of = [holdout_split(i, len(frames)) for i in range(len(frames))]
        out = {
            s: [f for f, si in zip(frames, split_of) if si == s] for s in ("train", "val", "test")
        }
    return meta, out


def _relative(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (with ``..`` where it lies outside it)."""
    return os.path.relpath(path.resolve(), root.resolve())
