"""What the pose stage reads: the views of a dataset or a bare folder of images, the truth kept
apart, the known intrinsics; refusals of inputs structure-from-motion cannot pose (see
:func:`pipeline.pose.stage.run_pose`)."""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core.conventions import (
    Pinhole,
    capture_split,
    checked_world_from_cam,
    intrinsics_from_json,
)
from pipeline.core.imageio import ImageError, ImageHeader, oriented, read_image, read_image_header
from pipeline.pose.config import NoKnownIntrinsicsError, PoseConfig, PoseError
from pipeline.pose.sharpness import blur_score, blurry_views

log = logging.getLogger(__name__)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


SAME_PICTURE_MAX_DIFF = (
    1.5 / 255
)  # two views are the same picture when no pixel differs by more than one 8-bit step


@dataclass
class Frame:
    name: str  # file name given to COLMAP
    sfm_path: Path  # image COLMAP reads
    image_rel: str  # path of the image in the output dataset
    src_image: Path  # image copied into the output dataset
    mask_src: Path | None
    true_pose: np.ndarray | None  # OpenGL camera-to-world, when known
    split: str


CHECK_MAX_SIDE = 1024  # the checks before SfM decode each view at most this many pixels a side


def checked_image(path: Path, max_side: int | None = None) -> np.ndarray:
    """An input image ``[h, w, c]``, upright, decoded by the one reader the nerf stage uses too (so
    an image it cannot read, or of a mode it refuses, fails here and not after SfM); with
    ``max_side``, at most that many pixels on its longer side."""
    try:
        return read_image(path, max_side=max_side)
    except ImageError as e:
        raise PoseError(str(e)) from e


def checked_header(path: Path) -> ImageHeader:
    """:func:`pipeline.core.imageio.read_image_header` with its errors as :class:`PoseError`."""
    try:
        return read_image_header(path)
    except ImageError as e:
        raise PoseError(str(e)) from e


def mask_in_stored_order(mask: Path, photo: ImageHeader) -> bool:
    """Whether ``mask`` holds its photo's *stored* pixels (to be turned upright with the photo's
    EXIF orientation) rather than the upright picture. A mask of the upright photo's size is
    upright (for a square photo both sizes agree, and it is taken as upright); a mask of a rotated
    photo's stored size, with no orientation of its own, was written by a tool that reads stored
    pixels and ignores EXIF.

    Raises:
        PoseError: the mask is unreadable, or of neither size (the message names both files).
    """
    m = checked_header(mask)
    if (m.width, m.height) == (photo.width, photo.height):
        return False
    stored = (photo.stored_width, photo.stored_height)
    if photo.orientation != 1 and m.orientation == 1 and (m.width, m.height) == stored:
        return True
    rotated = (
        f" (stored {stored[0]}x{stored[1]}, EXIF orientation {photo.orientation})"
        if photo.orientation != 1
        else ""
    )
    raise PoseError(
        f"{mask}: a {m.width}x{m.height} mask for a {photo.width}x{photo.height} photo{rotated}: a "
        "mask must have its photo's size"
    )


def upright_mask(mask: Path, photo: ImageHeader) -> np.ndarray:
    """``mask`` ``[h, w, c]`` as its photo is viewed (:func:`mask_in_stored_order`)."""
    img = checked_image(mask)
    return oriented(img, photo.orientation) if mask_in_stored_order(mask, photo) else img


def same_picture(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two decoded views are the same picture: same shape, no pixel apart by more than
    :data:`SAME_PICTURE_MAX_DIFF`."""
    return a.shape == b.shape and float(np.max(np.abs(a - b), initial=0.0)) <= SAME_PICTURE_MAX_DIFF


def inside_input(data_dir: Path, name: str, where: str, key: str) -> str:
    """``name`` (a path in the input transforms.json) normalised relative to ``data_dir``
    (``./images/../images/r.png`` -> ``images/r.png``), refused when it leaves ``data_dir``: the
    output dataset keeps each image under that relative path, which must stay inside it.

    Raises:
        PoseError: an absolute path, or one whose ``..`` climbs out of ``data_dir``, naming
            ``where`` (the frame), the key and the path.
    """
    if not isinstance(name, str) or not name:
        raise PoseError(f"{where}: {key} must name a file, got {name!r}")
    base = os.path.normpath(os.path.abspath(data_dir))
    joined = os.path.normpath(os.path.join(base, name))
    if os.path.commonpath([base, joined]) != base or joined == base:
        raise PoseError(
            f"{where}: {key} {name!r} lies outside the input directory {data_dir}; the posed "
            "dataset keeps each image under its path relative to the input, so copy or link the "
            "file into it and name it relative to it"
        )
    return Path(os.path.relpath(joined, base)).as_posix()


def discover(data_dir: Path) -> tuple[list[Frame], dict | None, dict]:
    """Frames, the input transforms.json (or None), and the input meta.json ({} if absent)."""
    if not data_dir.is_dir():
        raise PoseError(f"{data_dir}: input directory not found")
    tj = data_dir / "transforms.json"
    meta = (
        json.loads((data_dir / "meta.json").read_text())
        if (data_dir / "meta.json").is_file()
        else {}
    )
    if tj.is_file():
        try:
            t = json.loads(tj.read_text())
        except ValueError as e:
            raise PoseError(f"{tj}: not valid JSON: {e}") from e
        split_of = {}
        for s in ("train", "val", "test"):
            for n in t.get(f"{s}_filenames", []) or []:
                split_of[n] = s
        frames = []
        for k, f in enumerate(t.get("frames", [])):
            if not isinstance(f, dict) or not isinstance(f.get("file_path"), str):
                raise PoseError(f"{tj}: frame {k} has no file_path naming its image")
            where = f"{tj}: frame {k} ({f['file_path']})"
            rel = inside_input(data_dir, f["file_path"], where, "file_path")
            sfm_rel = inside_input(
                data_dir, f.get("white_file_path", rel), where, "white_file_path"
            )
            pose = (
                checked_world_from_cam(f["transform_matrix"], where)
                if "transform_matrix" in f
                else None
            )
            mask = (
                data_dir / inside_input(data_dir, f["mask_path"], where, "mask_path")
                if f.get("mask_path")
                else None
            )
            frames.append(
                Frame(
                    Path(sfm_rel).name,
                    data_dir / sfm_rel,
                    rel,
                    data_dir / rel,
                    mask,
                    pose,
                    split_of.get(f["file_path"], f.get("split", "train")),
                )
            )
        sfm_dirs = {fr.sfm_path.parent for fr in frames}
        if len(sfm_dirs) > 1:
            raise PoseError(
                f"{tj}: images live in several folders {sorted(map(str, sfm_dirs))}; COLMAP needs "
                "one"
            )
        return frames, t, meta
    folder = data_dir / "images" if (data_dir / "images").is_dir() else data_dir
    # files only: a folder named like an image (sub.png/) is not a view
    paths = sorted(
        p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    )
    masks = data_dir / MASKS_DIR if folder != data_dir else None
    frames = [
        Frame(
            p.name,
            p,
            f"images/{p.name}",
            p,
            mask_beside(p, masks),
            None,
            capture_split(i, len(paths)),
        )  # nothing names splits
        for i, p in enumerate(paths)
    ]
    return frames, None, meta


MASKS_DIR = "masks"  # a capture's masks, beside its images/ folder


def mask_beside(image: Path, masks: Path | None) -> Path | None:
    """The mask of ``image`` in the folder ``masks`` (a capture's ``masks/`` beside ``images/``),
    named as the image, as its stem with ``.png``, or as the image's name with ``.png`` added (the
    names the capture tools write); None when there is none."""
    if masks is None or not masks.is_dir():
        return None
    for name in (image.name, f"{image.stem}.png", f"{image.name}.png"):
        if (masks / name).is_file():
            return masks / name
    return None


def truth_apart(truth_dir: Path, frames: list[Frame]) -> tuple[dict, dict]:
    """The truth kept apart from the images (``truth_dir/transforms.json``, as synth's capture
    layout writes it in ``truth/``): each frame whose file stem matches a truth frame gets its true
    pose, for scoring only (views it lacks leave the run unscored). Returns the truth's
    transforms.json and meta.json ({} when absent).

    Raises:
        PoseError: no transforms.json in ``truth_dir``, or one that is not valid JSON.
    """
    tj = truth_dir / "transforms.json"
    if not tj.is_file():
        raise PoseError(
            f"{truth_dir}: no transforms.json with the true cameras (the truth to score against)"
        )
    try:
        t = json.loads(tj.read_text())
        meta = (
            json.loads((tj.parent / "meta.json").read_text())
            if (tj.parent / "meta.json").is_file()
            else {}
        )
    except ValueError as e:
        raise PoseError(f"{tj}: not valid JSON: {e}") from e
    poses = {
        Path(f["file_path"]).stem: checked_world_from_cam(
            f["transform_matrix"], f"{tj}: frame {k} ({f['file_path']})"
        )
        for k, f in enumerate(t.get("frames", []))
        if "transform_matrix" in f
    }
    for fr in frames:
        fr.true_pose = poses.get(Path(fr.name).stem)
    return t, meta


@dataclass(frozen=True)
class PoseInput:
    """The input directory as read and checked before SfM starts (nothing is written yet)."""

    data_dir: Path  # the input directory
    frames: list[Frame]  # every view, in input order
    transforms: dict | None  # the input transforms.json (None: a plain folder of images)
    meta: dict  # the input meta.json ({} if absent)
    intrinsics: (
        Pinhole | None
    )  # known intrinsics (and distortion) to keep fixed, or None to estimate them
    blur: list[dict] = field(
        default_factory=list
    )  # every input view's sharpness and verdict ([] when not checked)
    rejected: list[dict] = field(
        default_factory=list
    )  # views not given to COLMAP: {"name", "reason"}
    truth: dict | None = (
        None  # the truth's transforms.json kept apart (a bare folder's truth/), for scoring only
    )
    truth_meta: dict = field(default_factory=dict)  # its meta.json
    truth_dir: Path | None = (
        None  # where that truth lives (meta.json "truth": the eval stage scores against it)
    )
    headers: dict[str, ImageHeader] = field(default_factory=dict)  # name -> size, EXIF camera

    @property
    def names(self) -> list[str]:
        """The file names given to COLMAP, in input order."""
        return [fr.name for fr in self.frames]

    @property
    def sfm_dir(self) -> Path:
        """The one folder COLMAP reads the images from."""
        return self.frames[0].sfm_path.parent


def check_view_count(data_dir: Path, frames: list[Frame]) -> None:
    """Refuse inputs SfM cannot pose: no images, or a single one."""
    if not frames:
        raise PoseError(f"{data_dir}: no images (PNG or JPG) found")
    if len(frames) < 2:
        raise PoseError(
            f"{data_dir}: a single image cannot be posed; SfM needs at least 2 views "
            "(in practice 20 or more around an object)"
        )


def known_intrinsics(
    data_dir: Path, transforms: dict | None, sizes: dict[str, tuple[int, int]]
) -> Pinhole:
    """The PINHOLE camera of transforms.json for images of one size ``sizes`` (name -> (w, h))."""
    if transforms is None or "fl_x" not in transforms and "camera_angle_x" not in transforms:
        raise NoKnownIntrinsicsError(
            f"{data_dir}: known intrinsics need a transforms.json with fl_x/fl_y/cx/cy "
            "or camera_angle_x; estimate them instead"
        )
    distinct = set(sizes.values())
    if len(distinct) > 1:
        raise PoseError(
            f"{data_dir}: images have different sizes {sorted(distinct)}; known intrinsics need "
            "one size"
        )
    w, h = next(iter(distinct))
    t = transforms
    if (int(t.get("w", w)), int(t.get("h", h))) != (
        w,
        h,
    ):  # refused, not resized: the images may be crops
        raise PoseError(
            f"{data_dir}: transforms.json says {t.get('w')}x{t.get('h')} but the images are {w}x{h}"
        )
    return intrinsics_from_json(t, None, w, h, str(data_dir / "transforms.json"))


def prepare_input(data_dir: Path, cfg: PoseConfig, truth_dir: Path | None = None) -> PoseInput:
    """Discover the views of ``data_dir`` and check everything SfM needs before it runs; with
    ``truth_dir``, the true cameras kept apart (:func:`truth_apart`)."""
    frames, transforms, meta = discover(data_dir)
    check_view_count(data_dir, frames)
    truth, truth_meta = (
        truth_apart(Path(truth_dir), frames) if truth_dir is not None else (None, {})
    )
    sizes, first, n_same = {}, None, 0  # n_same: views that are the same picture as the first
    check_blur = cfg.reject_blurry if cfg.reject_blurry is not None else transforms is None
    sharpness = []
    headers = {}
    for fr in frames:
        img = checked_image(fr.sfm_path, CHECK_MAX_SIDE)
        headers[fr.name] = checked_header(fr.sfm_path)
        sizes[fr.name] = (headers[fr.name].width, headers[fr.name].height)
        if fr.mask_src is not None:  # refused now, not after SfM
            mask_in_stored_order(fr.mask_src, checked_header(fr.src_image))
        if check_blur:
            sharpness.append(blur_score(img))
        if first is None:
            first = img  # only the first is kept: every other is compared with it and dropped
        else:
            n_same += same_picture(first, img)
    intr = known_intrinsics(data_dir, transforms, sizes) if cfg.intrinsics == "known" else None
    names = [fr.name for fr in frames]
    if len(set(names)) != len(names):
        raise PoseError(f"{data_dir}: image file names are not unique")
    if n_same == len(frames) - 1:
        raise PoseError(
            f"{data_dir}: all {len(frames)} views are the same picture ({frames[0].name} and every "
            "other differ by at most one 8-bit step per pixel): the camera did not move, so there "
            "is no baseline to triangulate from; capture the object from different positions"
        )
    blur = blurry_views(names, sharpness, cfg.blur_min_ratio, cfg.blur_min_px) if check_blur else []
    rejected = [{"name": b["name"], "reason": b["reason"]} for b in blur if not b["kept"]]
    if rejected:
        out = {r["name"] for r in rejected}
        log.info("%s: %d blurry views not given to COLMAP: %s", data_dir, len(out), sorted(out))
        frames = [fr for fr in frames if fr.name not in out]
        if len(frames) < 2:
            raise PoseError(
                f"{data_dir}: {len(rejected)} of {len(names)} views are blurry "
                f"({rejected[0]['reason']}); too few sharp views remain; retake them, or turn the "
                "check off (reject_blurry=False)"
            )
    return PoseInput(
        data_dir,
        frames,
        transforms,
        meta,
        intr,
        blur,
        rejected,
        truth,
        truth_meta,
        Path(truth_dir) if truth_dir is not None else None,
        {fr.name: headers[fr.name] for fr in frames},
    )
