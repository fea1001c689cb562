"""Load multi-view datasets into one structure, whatever layout they come in (:func:`load_dataset`).

Layouts, detected from the files (no per-scene constants; each is described in
:func:`load_dataset`): nerflab synth output, the Blender "NeRF-synthetic" layout, nerfstudio-style
``transforms.json`` (ns-process-data, instant-ngp, other tools) and a COLMAP sparse model.

Depth: ``Views.depth_files`` names float ``.npy`` z-depths in scene units only (``depth_npy_path``,
else a ``depth_file_path`` ending in ``.npy``); a PNG depth (nerfstudio's) is read with
:func:`pipeline.core.depthio.read_depth` and the dataset's ``depth_unit_scale_factor``.

Colour: images of every mode (palette, grey, grey + alpha, CMYK, 16-bit, ...) are read by
:func:`pipeline.core.imageio.read_image`, one rule per mode; their values are sRGB-encoded and
decoded to linear with the IEC 61966-2-1 curve. Straight alpha (from the image, or from
``mask_path``) premultiplies the linear colour, and the image is composited over the background
colour *in linear space*: ``rgb = c * a + (1 - a) * bg``. The background is white for images with
alpha (transparent renders, as NeRF-synthetic is used) and black otherwise, unless
``DataConfig.background`` says otherwise; the model composites its prediction with the same rule
(:func:`nerf.components.volume.composite`).

Cameras: poses are OpenGL camera-to-world matrices (:mod:`pipeline.core.conventions`), checked on
reading with the intrinsics (``checked_world_from_cam``, ``intrinsics_from_json``).

Scene box: :func:`scene_box` (an explicit AABB, else the visual hull of the training silhouettes,
the SfM points' box, the cameras' common frustum, each padded; the last resort is the cube around
the cameras' focus point that near/far allow: the JSON's, else Blender's documented 2 and 6).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from nerf.components.rays import view_rays
from nerf.config import DataConfig
from nerf.data import bounds
from nerf.data.common_size import common_size, to_size
from nerf.data.frame_paths import check_frame_paths
from nerf.data.layout_colmap import colmap_dirs, read_colmap
from nerf.data.layout_json import read_blender, read_transforms_json
from nerf.data.plain_background import background_alpha, plain_background
from nerf.types import SceneBox, box_side
from pipeline.core.colmap_io import model_files
from pipeline.core.conventions import (
    DOLLY_FILE,
    Pinhole,
    checked_world_from_cam,
    focus_point,
    intrinsics_from_json,
)
from pipeline.core.depthio import exact_depth_path
from pipeline.core.errors import DatasetError
from pipeline.core.fsutil import read_json_object
from pipeline.core.imageio import ImageError, linear_from_srgb, read_image, read_image_header
from pipeline.core.interop import box_from_ngp

log = logging.getLogger(__name__)

BLENDER_NEAR_FAR = (2.0, 6.0)  # the NeRF-synthetic convention (the paper's reference code)
RECOVERED_POSE_SLACK = 0.03  # footprints grow by this fraction of the image side for SfM poses
# a carved cell must be seen by this fraction of the training views (nerf.data.bounds)
HULL_MIN_SEEN = 0.75


@dataclass
class Views:
    """One split: images composited over the background, poses, intrinsics."""

    names: list[str]
    images: np.ndarray  # [n, h, w, 3] float32 linear, composited over the background
    alphas: np.ndarray | None  # [n, h, w] float32 or None
    poses: np.ndarray  # [n, 4, 4] OpenGL camera-to-world
    cams: list[Pinhole]
    depth_files: list[str | None] = field(default_factory=list)
    # pixel footprint relative to the split's finest views (2: half the resolution, same camera)
    scale: float = 1.0
    lossmult: float = 1.0  # each pixel's weight in the loss (mip-NeRF's; scale^2 unless given)

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class SceneData:
    root: Path
    layout: str  # "nerflab", "blender", "nerfstudio" or "colmap"
    splits: dict[str, Views]
    box: SceneBox
    background: tuple[float, float, float]
    has_alpha: bool
    fingerprint: str
    meta: dict  # the dataset's meta.json when present (synth truth: view dependence, AABB, ...)
    downscale: int = 1
    # where the box came from: aabb, visual_hull, sfm_points, frustum, cameras
    box_source: str = "aabb"
    box_reason: str = ""  # what was measured, for the run's decisions
    downscale_reason: str = ""  # why the images are read at ``downscale``
    # multi-scale data (frames with ``scale`` / ``lossmult``): each split's views at coarser
    # scales, coarsest last; ``splits`` holds the finest (:func:`scale_groups`)
    coarser: dict[str, list[Views]] = field(default_factory=dict)

    def at_all_scales(self, split: str) -> list[Views]:
        """The split's views, one :class:`Views` per scale, finest first."""
        return [self.splits[split], *self.coarser.get(split, [])]


def _read_json(path: Path) -> dict:
    return read_json_object(path, DatasetError)


def _image_path(root: Path, file_path: str) -> Path:
    p = root / file_path
    if p.suffix == "" or not p.exists():
        for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
            q = p.with_name(p.name + ext) if p.suffix == "" else p.with_suffix(ext)
            if q.exists():
                return q
    return p


def _read_image(path: Path, upright: bool = True) -> np.ndarray:
    """``[h, w, 3 or 4]`` of any image mode (palette, grey + alpha, CMYK, 16-bit, ...: the rules of
    :func:`pipeline.core.imageio.read_image`), its errors raised as DatasetError (same message)."""
    try:
        return read_image(path, upright=upright)
    except ImageError as e:
        raise DatasetError(str(e)) from e


def stored_order(meta: dict, f: dict, path: Path) -> bool:
    """Whether a frame's image is read in stored order rather than upright: its EXIF orientation
    swaps the sides and the dataset's ``w``/``h`` (per frame, else shared) are the stored sides, as
    in datasets whose cameras were computed by tools that ignore the EXIF orientation."""
    w, h = f.get("w", meta.get("w")), f.get("h", meta.get("h"))
    if w is None or h is None:
        return False
    try:
        head = read_image_header(path)
    except ImageError as e:
        raise DatasetError(str(e)) from e
    stored = (head.stored_width, head.stored_height)
    return stored != (head.width, head.height) and (int(w), int(h)) == stored


def _load_rgba(path: Path, upright: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Linear rgb ``[h, w, 3]`` and straight alpha ``[h, w]`` (None when the image has none)."""
    img = _read_image(path, upright)
    rgb = linear_from_srgb(img[..., :3]).astype(np.float32)
    alpha = img[..., 3].astype(np.float32) if img.shape[-1] == 4 else None
    return rgb, alpha


def downscale_image(x: np.ndarray, k: int) -> np.ndarray:
    """Box-filter downscale of ``[h, w, ...]`` by ``k`` (cropping to a multiple of k): float32
    stays float32, anything else becomes float64."""
    if k == 1:
        return x
    dt = np.float32 if x.dtype == np.float32 else np.float64
    h, w = (x.shape[0] // k) * k, (x.shape[1] // k) * k
    acc = np.zeros((h // k, w // k, *x.shape[2:]), dt)
    for i in range(k):  # k^2 strided sums: 4x faster than a mean over reshaped axes
        for j in range(k):
            acc += x[i:h:k, j:w:k]
    return acc * dt(1.0 / (k * k))


# The layouts a dataset may come in, tried in this order: each returns (layout, meta, splits) or
# None when its files are not there. A new layout is a reader here (nerf/data/layout_*.py).
LAYOUT_READERS: tuple[Callable[[Path], tuple[str, dict, dict[str, list[dict]]] | None], ...] = (
    read_transforms_json,
    read_blender,
    read_colmap,
)


def _with_dolly(root: Path, found: tuple[str, dict, dict[str, list[dict]]]):
    """``found`` with the split ``"dolly"``: the frames of ``root/transforms_dolly.json`` (a
    multi-scale benchmark's dolly with its truth), when the file is there."""
    path = root / DOLLY_FILE
    if not path.is_file():
        return found
    frames = read_json_object(path, DatasetError).get("frames")
    if not isinstance(frames, list):
        raise DatasetError(f"{path}: no frames list")
    layout, meta, splits = found
    return layout, meta, {**splits, "dolly": frames}


def _frames_by_split(root: Path) -> tuple[str, dict, dict[str, list[dict]]]:
    """(layout, top-level meta, {split: frames}) of the first layout whose files ``root`` holds
    (and the split ``"dolly"`` of :func:`_with_dolly`)."""
    for read in LAYOUT_READERS[:2]:
        found = read(root)
        if found is not None:
            return _with_dolly(root, found)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    for read in LAYOUT_READERS[2:]:
        found = read(root)
        if found is not None:
            return _with_dolly(root, found)
    raise DatasetError(
        f"{root}: no transforms.json, transforms_train.json or COLMAP model (cameras + images "
        f".bin/.txt in it, sparse/0 or colmap/sparse/0); not a dataset directory"
    )


def _box_from_cameras(poses: np.ndarray, near: float, far: float) -> SceneBox:
    """Cube around the least-squares point nearest all optical axes (see module docstring)."""
    o = poses[:, :3, 3]
    centre = focus_point(poses)
    dist = float(np.median(np.linalg.norm(o - centre, axis=1)))
    half = max(far - dist, 0.5 * (far - near), 1e-6)
    return SceneBox(tuple((centre - half).tolist()), tuple((centre + half).tolist()))


def _dataset_files_hash(root: Path) -> "hashlib._Hash":
    """A running hash, seeded with the layout's JSON files (images are added as they are read)."""
    h = hashlib.sha256()
    for name in (
        "transforms.json",
        "transforms_train.json",
        "transforms_val.json",
        "transforms_test.json",
    ):
        if (root / name).is_file():
            h.update((root / name).read_bytes())
    if not (root / "transforms.json").is_file() and not (root / "transforms_train.json").is_file():
        colmap = colmap_dirs(root) if root.is_dir() else None
        if colmap is not None:  # a COLMAP model: its cameras and poses
            ext = model_files(colmap[0])
            for name in (f"cameras.{ext}", f"images.{ext}"):
                h.update((colmap[0] / name).read_bytes())
    return h


class _Frame(NamedTuple):
    premult: np.ndarray  # [h, w, 4] linear rgb * alpha, alpha (alpha 1 for opaque images)
    has_alpha: bool
    pose: np.ndarray  # [4, 4] OpenGL camera-to-world
    cam: Pinhole


def _frame_labels(root: Path, meta: dict, split: str, frames: list[dict]) -> list[str]:
    """``"<json file>: frame <index in that file's frames> (<file_path>)"`` of each frame, for
    messages."""
    if split == "dolly":
        return [
            f"{root / DOLLY_FILE}: frame {i} ({f.get('file_path')})" for i, f in enumerate(frames)
        ]
    if "colmap_model" in meta:
        ext = model_files(Path(meta["colmap_model"]))
        return [
            f"{Path(meta['colmap_model']) / f'images.{ext}'}: image {f['colmap_name']}"
            for f in frames
        ]
    tj = root / "transforms.json"
    if tj.is_file():  # the split's frames are a selection of this file's frames
        index = {id(g): k for k, g in enumerate(meta.get("frames") or [])}
        return [
            f"{tj}: frame {index.get(id(f), i)} ({f.get('file_path')})"
            for i, f in enumerate(frames)
        ]
    return [
        f"{root / f'transforms_{split}.json'}: frame {i} ({f.get('file_path')})"
        for i, f in enumerate(frames)
    ]


def _check_paths(root: Path, meta: dict, frames: dict[str, list[dict]], cfg: DataConfig) -> None:
    """Refuse frames of any split that name files outside the dataset
    (:func:`nerf.data.frame_paths.check_frame_paths`, off with ``cfg.allow_outside_root``)."""
    for s, fs in frames.items():
        labels = _frame_labels(root, meta, s, fs)
        check_frame_paths(root, meta, fs, labels, cfg.allow_outside_root)


def _load_frame(root: Path, meta: dict, f: dict, downscale: int, h, where: str) -> _Frame:
    """One frame: image (+ alpha or mask), premultiplied, downscaled; its pose and intrinsics."""
    if "file_path" not in f or "transform_matrix" not in f:
        raise DatasetError(f"{where}: the frame lacks file_path or transform_matrix")
    path = _image_path(root, f["file_path"])
    rgb, alpha = _load_rgba(path, upright=not stored_order(meta, f, path))
    h.update(path.read_bytes())
    if alpha is None and f.get("mask_path"):
        mask_path = root / f["mask_path"]
        if not mask_path.is_file():
            raise DatasetError(f"{mask_path}: mask not found")
        alpha = _read_image(mask_path)[..., 0]  # masks are coverage values, not sRGB-encoded
    pose = checked_world_from_cam(f["transform_matrix"], where)
    cam = intrinsics_from_json(meta, f, rgb.shape[1], rgb.shape[0], where)
    a = alpha if alpha is not None else np.ones(rgb.shape[:2], np.float32)
    premult = downscale_image(np.concatenate([rgb * a[..., None], a[..., None]], -1), downscale)
    return _Frame(
        premult, alpha is not None, pose, cam.downscaled(downscale) if downscale > 1 else cam
    )


def _load_split(
    root: Path, meta: dict, split: str, frames: list[dict], downscale: int, h
) -> tuple[Views, bool]:
    """A split's views, premultiplied (composited later), and whether its images carry alpha."""
    loaded = [
        _load_frame(root, meta, f, downscale, h, where)
        for f, where in zip(frames, _frame_labels(root, meta, split, frames))
    ]
    if not loaded:
        return Views(
            [], np.zeros((0, 1, 1, 4), np.float32), None, np.zeros((0, 4, 4)), [], []
        ), False
    if len({fr.premult.shape for fr in loaded}) != 1:
        loaded = _at_common_size(root, split, frames, loaded)
    premult = np.stack([fr.premult for fr in loaded])  # [n, h, w, 4]
    views = Views(
        [f["file_path"] for f in frames],
        premult,
        None,
        np.stack([fr.pose for fr in loaded]),
        [fr.cam for fr in loaded],
        [exact_depth_path(f) for f in frames],
    )
    return views, loaded[0].has_alpha


def _at_common_size(root: Path, split: str, frames: list[dict], loaded: list[_Frame]):
    """The split's views at its most common image size (:mod:`nerf.data.common_size`), each
    change logged once."""
    h, w = common_size([fr.premult.shape[:2] for fr in loaded])
    out, changed = [], []
    for f, fr in zip(frames, loaded):
        img, pose, cam, done = to_size(fr.premult, fr.pose, fr.cam, h, w)
        if done:
            changed.append(f"{f['file_path']} ({done})")
        out.append(_Frame(img, fr.has_alpha, pose, cam))
    log.info(
        "%s: split %r mixes image sizes; %d views brought to %dx%d: %s",
        root,
        split,
        len(changed),
        w,
        h,
        "; ".join(changed[:5]) + (" ..." if len(changed) > 5 else ""),
    )
    return out


def _keyed(views: Views, colour: np.ndarray) -> Views:
    """Premultiplied opaque views with the plain background ``colour`` connected to the border
    made transparent (:func:`nerf.data.plain_background.background_alpha`)."""
    if not len(views):
        return views
    out = views.images.copy()  # [n, h, w, 4]
    for i in range(len(out)):
        a = background_alpha(out[i, ..., :3], colour)  # [h, w]
        out[i, ..., :3] *= a[..., None]
        out[i, ..., 3] = a
    return dataclasses.replace(views, images=out)


def background_colour(choice: str, has_alpha: bool) -> tuple[float, float, float]:
    """The fixed colour the images are composited over (white behind transparent renders)."""
    if choice in ("auto", "learned"):  # learned: targets as auto; the model adds its background
        return (1.0, 1.0, 1.0) if has_alpha else (0.0, 0.0, 0.0)
    return (1.0, 1.0, 1.0) if choice == "white" else (0.0, 0.0, 0.0)


def _composite(views: Views, has_alpha: bool, bg: tuple[float, float, float]) -> Views:
    """Premultiplied ``[n, h, w, 4]`` -> rgb over ``bg`` in linear space, alpha kept when the data
    has it."""
    premult = views.images
    alphas = premult[..., 3] if has_alpha and len(views) else None
    rgb = premult[..., :3]
    if alphas is not None:
        rgb = (rgb + (1.0 - alphas[..., None]) * np.asarray(bg, np.float32)).astype(np.float32)
    return dataclasses.replace(
        views,
        images=np.ascontiguousarray(rgb) if len(views) else np.zeros((0, 1, 1, 3), np.float32),
        alphas=alphas,
    )


class BoxChoice(NamedTuple):
    box: SceneBox
    source: str  # aabb | visual_hull | sfm_points | frustum | cameras
    reason: str


def _as_scene_box(lo, hi) -> SceneBox:
    """A :class:`SceneBox` from any pair of 3-sequences (JSON lists, numpy arrays)."""
    return SceneBox(tuple(float(x) for x in lo), tuple(float(x) for x in hi))


def has_silhouettes(alphas: np.ndarray | None) -> bool:
    """True when most views show an object against transparency (else a visible background)."""
    if alphas is None or not len(alphas):
        return False
    clear = (alphas < 0.5).mean(axis=(1, 2))  # [n] transparent fraction per view
    return bool(np.mean((clear > 0.01) & (clear < 0.99)) >= 0.5)


def _search_far(meta: dict, layout: str, poses: np.ndarray) -> float:
    """How far the cameras see: the JSON's ``far``, Blender's 6, else twice the camera distance to
    the focus."""
    if "far" in meta:
        return float(meta["far"])
    if layout == "blender":
        return BLENDER_NEAR_FAR[1]
    return 2.0 * float(np.median(np.linalg.norm(poses[:, :3, 3] - focus_point(poses), axis=1)))


def scene_box(meta: dict, ds_meta: dict, layout: str, train: Views, padding: float) -> BoxChoice:
    """The scene box, in order of preference (each choice says why):

    1. an explicit ``aabb`` in transforms.json or meta.json (not one the pose stage took from SfM
       points);
    2. the visual hull of the training silhouettes (images with alpha or masks), see
       :mod:`nerf.data.bounds`;
    3. the pose stage's box around the sparse SfM points;
    4. instant-ngp's ``aabb_scale`` cube (``pipeline.core.interop.box_from_ngp``; not padded: it is
       loose already);
    5. the cameras' common frustum (the cells two thirds of the cameras see);
    6. the cube around the cameras' focus point that near/far allow (the last resort).
    Every other box is grown by ``padding`` per side.
    """
    aabb = meta.get("aabb") or ds_meta.get("aabb")
    from_sfm = meta.get("aabb_source") == "sfm_points"
    if aabb is not None and not from_sfm:
        box = _as_scene_box(*aabb).padded(padding)
        return BoxChoice(box, "aabb", f"the dataset's aabb (side {box_side(*aabb):.3g})")
    far = _search_far(meta, layout, train.poses)
    search = bounds.search_box(train.poses, far)
    # the object stays inside most frames (else the hull and the frustum would cut it)
    framed = True
    if has_silhouettes(train.alphas):
        cut = bounds.leaves_frame(train.alphas)
        framed = float(cut.mean()) <= 1 - HULL_MIN_SEEN
    if has_silhouettes(train.alphas) and framed:
        t0 = time.perf_counter()
        # recovered poses are off by up to a few pixels (the pose stage calls 2 degrees correct):
        # grow every footprint by that much so that their silhouettes' disagreement cuts nothing
        dilate = (
            math.ceil(RECOVERED_POSE_SLACK * max(train.cams[0].w, train.cams[0].h))
            if from_sfm
            else 0
        )
        carved = bounds.visual_hull(
            search, train.alphas, train.poses, train.cams, min_seen=HULL_MIN_SEEN, dilate_px=dilate
        )
        if carved.box is not None:
            box = carved.box.padded(padding)
            return BoxChoice(
                _as_scene_box(box.lo, box.hi),
                "visual_hull",
                f"carved with {carved.n_views} training silhouettes"
                f"{f' (footprints grown by {dilate} px: recovered poses)' if dilate else ''}: "
                f"side {carved.box.side:.3g} "
                f"({time.perf_counter() - t0:.1f} s)",
            )
    if aabb is not None:
        box = _as_scene_box(*aabb).padded(padding)
        return BoxChoice(
            box,
            "sfm_points",
            f"the pose stage's box around the SfM points (side {box_side(*aabb):.3g})",
        )
    try:
        ngp = box_from_ngp(meta)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"transforms.json: {e}") from e
    # instant-ngp's cube: an upper bound of where the scene lies, so after the hull
    if ngp is not None:
        return BoxChoice(
            _as_scene_box(*ngp),
            "ngp_aabb_scale",
            f"instant-ngp's aabb_scale {meta['aabb_scale']} cube at scale "
            f"{meta.get('scale', 0.33)} (side {box_side(*ngp):.3g})",
        )
    frustum = bounds.common_frustum(search, train.poses, train.cams) if framed else None
    if frustum is not None:
        box = frustum.padded(padding)
        return BoxChoice(
            _as_scene_box(box.lo, box.hi),
            "frustum",
            f"no aabb, no silhouettes: the region two thirds of the {len(train)} cameras see "
            f"within {far:.3g} (side {frustum.side:.3g})",
        )
    near = float(meta.get("near", BLENDER_NEAR_FAR[0]))
    box = _box_from_cameras(train.poses, near, far)
    why = (
        "the silhouettes touch the image border in most views (the object leaves the frame, so a "
        "hull would cut it)"
        if not framed
        else "no aabb, no silhouettes, no common view"
    )
    return BoxChoice(
        box,
        "cameras",
        f"{why}: the cube near/far allow around the cameras' focus point "
        f"(side {box_side(box.lo, box.hi):.3g})",
    )


def load_dataset(
    root: str | Path, cfg: DataConfig = DataConfig(), splits=("train", "val", "test")
) -> SceneData:
    """Read a dataset directory (any supported layout) into :class:`SceneData`.

    Layouts (detected from the files, no per-scene constants):

    1. nerflab synth output: ``transforms.json`` with ``train_filenames`` / ``val_filenames`` /
       ``test_filenames`` and an ``aabb`` (also in ``meta.json``);
    2. the Blender "NeRF-synthetic" layout: ``transforms_{train,val,test}.json`` with
       ``camera_angle_x`` and extension-less ``file_path`` (``./train/r_0`` -> ``train/r_0.png``);
    3. nerfstudio-style ``transforms.json`` from other tools: ``fl_x/fl_y/cx/cy`` (global or per
       frame) or ``camera_angle_x``, optional ``mask_path``; without split lists every 8th frame is
       a test view (the LLFF convention) and the frame after it a validation view. This covers
       ns-process-data's output (``OPENCV`` intrinsics with ``k1 k2 p1 p2``; ``applied_transform``
       only records how its poses were made, they are read as they are; ``depth_file_path`` PNGs in
       ``depth_unit_scale_factor`` units, :mod:`pipeline.core.depthio`) and instant-ngp's (its
       ``aabb_scale`` cube, at its ``scale`` / ``offset``, bounds the scene where nothing tighter is
       known: :func:`pipeline.core.interop.box_from_ngp`; per-frame ``sharpness`` is accepted and
       not used; ``OPENCV_FISHEYE`` and instant-ngp's ``is_fisheye`` are the OpenCV fisheye model of
       :mod:`pipeline.core.distortion`);
    4. a COLMAP sparse model (``nerflab train COLMAP_DIR``): ``cameras`` + ``images`` (``.bin`` or
       ``.txt``, :mod:`pipeline.core.colmap_io`) in ``DIR``, ``DIR/sparse/0``,
       ``DIR/colmap/sparse/0`` or ``DIR/sparse``; the images in the first of ``DIR/images``,
       ``DIR/../images``, ``DIR/../../images`` (``../../..`` too) that holds them; the COLMAP world
       frame as it is (OpenCV cameras turned OpenGL); splits from nerfstudio's ``train_list.txt`` /
       ``val_list.txt`` (or ``validation_list.txt``) / ``test_list.txt`` beside the model or the
       images, else the every-8th rule in name order.
    """
    root = Path(root)
    if cfg.downscale not in DOWNSCALES + (0,):
        raise DatasetError(f"downscale must be 0 (auto), 1, 2, 4, 8 or 16, got {cfg.downscale}")
    layout, meta, frames = _frames_by_split(root)
    _check_paths(root, meta, frames, cfg)
    if not frames.get("train"):
        raise DatasetError(f"{root}: the dataset has no training views")
    k, k_reason = downscale_of(root, meta, frames["train"], cfg)
    if cfg.n_train_images is not None and not 0 < cfg.n_train_images <= len(frames["train"]):
        raise DatasetError(
            f"{root}: n_train_images={cfg.n_train_images} but the dataset has "
            f"{len(frames['train'])} training views"
        )
    frames = {**frames, "train": _used_training_frames(frames, cfg)}
    h = _dataset_files_hash(root)
    premult, alpha_of, coarse = {}, {}, {}
    for s in splits:
        groups = scale_groups(frames.get(s, []), f"{root}: split {s!r}")
        for g, (scale, lossmult, fs) in enumerate(groups):
            views, alpha = _load_split(root, meta, s, fs, k, h)
            views = dataclasses.replace(views, scale=scale, lossmult=lossmult)
            if g == 0:
                premult[s], alpha_of[s] = views, alpha
            else:
                coarse.setdefault(s, []).append(views)
    # the first non-empty split decides
    has_alpha = next((alpha_of[s] for s in splits if len(premult[s])), False)
    bg = background_colour(cfg.background, has_alpha)
    plain, plain_reason = None, ""
    if not has_alpha and cfg.background == "auto":
        first = next((premult[s] for s in splits if len(premult[s])), None)
        plain, plain_reason = plain_background(first.images[..., :3]) if first else (None, "")
    if plain is not None:
        premult = {s: _keyed(v, plain) for s, v in premult.items()}
        coarse = {s: [_keyed(v, plain) for v in vs] for s, vs in coarse.items()}
        has_alpha, bg = True, tuple(float(x) for x in plain)
        log.info("%s: a plain background, made transparent: %s", root, plain_reason)
    loaded = {s: _composite(v, has_alpha, bg) for s, v in premult.items()}
    coarse = {s: [_composite(v, has_alpha, bg) for v in vs] for s, vs in coarse.items()}
    ds_meta = _read_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    # the training views decide the box; a loader asked for other splits only (eval) uses those
    box_views = loaded["train"] if "train" in loaded else next(v for v in loaded.values())
    choice = scene_box(meta, ds_meta, layout, box_views, cfg.box_padding)
    return SceneData(
        root,
        layout,
        loaded,
        choice.box,
        bg,
        bool(has_alpha),
        h.hexdigest()[:16],
        ds_meta,
        k,
        choice.source,
        choice.reason,
        k_reason,
        coarse,
    )


def _frame_scale(f: dict, where: str) -> tuple[float, float]:
    """``(scale, lossmult)`` of a frame: its ``scale`` (else ``sqrt(lossmult)``, else 1) and its
    ``lossmult`` (else ``scale^2``)."""
    vals = {}
    for key in ("scale", "lossmult"):
        if key in f:
            try:
                vals[key] = float(f[key])
            except (TypeError, ValueError):
                vals[key] = float("nan")
            if not (math.isfinite(vals[key]) and vals[key] > 0):
                raise DatasetError(
                    f"{where}: frame {f.get('file_path')}: {key} must be a positive number, "
                    f"got {f[key]!r}"
                )
    scale = vals.get("scale", math.sqrt(vals.get("lossmult", 1.0)))
    return scale, vals.get("lossmult", scale * scale)


def scale_groups(frames: list[dict], where: str) -> list[tuple[float, float, list[dict]]]:
    """A split's frames grouped by pixel footprint, finest first: ``(scale, lossmult, frames)``.

    Frames that carry ``scale`` or ``lossmult`` (mip-NeRF's multi-scale layout, ``nerflab synth
    --multiscale``) are grouped by scale, rescaled so that the finest group's is 1; a split without
    them is one group of scale 1. Each group is loaded as one :class:`Views` (its frames share a
    size), so a multi-scale split is not brought to one common size."""
    if not any("scale" in f or "lossmult" in f for f in frames):
        return [(1.0, 1.0, frames)] if frames else [(1.0, 1.0, [])]
    by: dict[float, list[dict]] = {}
    mult: dict[float, float] = {}
    for f in frames:
        scale, lossmult = _frame_scale(f, where)
        key = round(scale, 6)
        by.setdefault(key, []).append(f)
        mult.setdefault(key, lossmult)
    finest = min(by)
    return [(key / finest, mult[key] / mult[finest], by[key]) for key in sorted(by)]


DOWNSCALES = (1, 2, 4, 8, 16)
AUTO_MAX_SIDE = 1024  # downscale 0 (auto): training images at most this many pixels a side


def downscale_of(root: Path, meta: dict, train: list[dict], cfg: DataConfig) -> tuple[int, str]:
    """The downscale factor a run of ``cfg`` reads the images at, and why: ``cfg.downscale``, or
    for 0 (auto) the smallest factor that brings the first training image's longer side to at
    most :data:`AUTO_MAX_SIDE` pixels (read from its header; no image is decoded)."""
    if cfg.downscale:
        return cfg.downscale, "asked for"
    path = _image_path(root, _finest_frame(train)["file_path"])
    try:
        head = read_image_header(path)
    except ImageError as e:
        raise DatasetError(str(e)) from e
    side = max(head.width, head.height)
    k = next((k for k in DOWNSCALES if side / k <= AUTO_MAX_SIDE), DOWNSCALES[-1])
    return k, (
        f"the training images are {side} px on their longer side; 1/{k} gives "
        f"{side // k} px (at most {AUTO_MAX_SIDE})"
    )


def _finest_frame(frames: list[dict]) -> dict:
    """The first frame of the finest scale (:func:`scale_groups`)."""
    return scale_groups(frames, "training frames")[0][2][0]


def _used_training_frames(frames: dict[str, list[dict]], cfg: DataConfig) -> list[dict]:
    """The training frames a run of ``cfg`` uses: the first ``n_train_images`` (all of them without
    it)."""
    train = frames.get("train", [])
    return train if cfg.n_train_images is None else train[: cfg.n_train_images]


class DatasetIdentity(NamedTuple):
    """What tells datasets apart, read without decoding the images (eval's lineage check)."""

    # the SceneData.fingerprint of load_dataset(root, cfg, splits=("train", "val"))
    fingerprint: str
    train_names: list[str]  # file_path of the training frames a run of cfg uses
    image_size: tuple[int, int]  # (w, h) of the first training image at cfg.downscale
    meta: dict  # the dataset's meta.json ({} when it has none)


def dataset_identity(root: str | Path, cfg: DataConfig) -> DatasetIdentity:
    """The :class:`DatasetIdentity` of a dataset directory as a run of ``cfg`` would read it.

    The fingerprint is the one a training run records (meta.json ``data_fingerprint``): the layout's
    JSON files and the bytes of the training (after ``n_train_images``) and validation images,
    hashed exactly as :func:`load_dataset` does, from the files alone. No image is decoded (the
    size is the first training image's header's, oriented as :func:`load_dataset` reads it).
    """
    root = Path(root)
    _, meta, frames = _frames_by_split(root)
    _check_paths(root, meta, frames, cfg)
    train = _used_training_frames(frames, cfg)
    if not train:
        raise DatasetError(f"{root}: the dataset has no training views")
    h = _dataset_files_hash(root)
    labels = _frame_labels(root, meta, "train", train) + _frame_labels(
        root, meta, "val", frames.get("val", [])
    )
    for f, where in zip(train + frames.get("val", []), labels):
        if "file_path" not in f:
            raise DatasetError(f"{where}: the frame lacks file_path")
        path = _image_path(root, f["file_path"])
        try:
            h.update(path.read_bytes())
        except OSError as e:
            raise DatasetError(f"{path}: cannot read: {e.strerror}") from e
    finest = _finest_frame(train)
    first = _image_path(root, finest["file_path"])
    try:
        head = read_image_header(first)
    except ImageError as e:
        raise DatasetError(str(e)) from e
    stored = stored_order(meta, finest, first)
    iw, ih = (head.stored_width, head.stored_height) if stored else (head.width, head.height)
    k = downscale_of(root, meta, train, cfg)[0]
    ds_meta = _read_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    size = (iw // k, ih // k)
    return DatasetIdentity(h.hexdigest()[:16], [f["file_path"] for f in train], size, ds_meta)


def ray_pool(views: Views) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All pixels of a split as flat tensors: origins, dirs ``[n, 3]`` and target rgb ``[n, 3]``."""
    os_, ds_ = [], []
    for pose, cam in zip(views.poses, views.cams):
        o, d = view_rays(pose, cam)
        os_.append(o.reshape(-1, 3))
        ds_.append(d.reshape(-1, 3))
    rgb = torch.from_numpy(views.images.reshape(-1, 3).astype(np.float32))
    return torch.cat(os_), torch.cat(ds_), rgb
