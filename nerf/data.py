"""Load multi-view datasets into one structure, whatever layout they come in.

Layouts (detected from the files, no per-scene constants):
  1. nerflab synth output: ``transforms.json`` with ``train_filenames`` / ``val_filenames`` /
     ``test_filenames`` and an ``aabb`` (also in ``meta.json``);
  2. the Blender "NeRF-synthetic" layout: ``transforms_{train,val,test}.json`` with
     ``camera_angle_x`` and extension-less ``file_path`` (``./train/r_0`` -> ``train/r_0.png``);
  3. nerfstudio-style ``transforms.json`` from other tools: ``fl_x/fl_y/cx/cy`` (global or per
     frame) or ``camera_angle_x``, optional ``mask_path``; without split lists every 8th frame is a
     test view (the LLFF convention) and the frame after it a validation view.

Colour handling, exactly: 8-bit PNG/JPEG values are sRGB-encoded; they are decoded to linear with
the IEC 61966-2-1 curve. Straight alpha (from the image, or from ``mask_path``) premultiplies the
linear colour, and the image is composited over the background colour *in linear space*:
``rgb = c * a + (1 - a) * bg``. The background is white for images with alpha (transparent
renders, as NeRF-synthetic is used) and black otherwise, unless ``DataConfig.background`` says
otherwise; the model composites its prediction with the same rule (``nerf.volume.composite``).

Poses are OpenGL camera-to-world matrices (``pipeline.core.conventions``).

Scene box: the dataset's AABB (nerflab datasets) grown by ``box_padding``. Datasets without one
(Blender) give ``near``/``far`` instead (keys in the JSON, else Blender's documented 2 and 6); the
box is then the cube around the point the cameras look at whose half-size keeps every ray's
``[near, far]`` segment near it: ``far - median camera distance``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.core.conventions import Pinhole, pixel_rays_opengl
from pipeline.core.errors import NerflabError
from pipeline.core.imageio import linear_from_srgb, read_png

from .config import DataConfig
from .renderer import SceneBox

BLENDER_NEAR_FAR = (2.0, 6.0)  # the NeRF-synthetic convention (the paper's reference code)


class DatasetError(NerflabError, ValueError):
    """A dataset cannot be read; the message names the file and the problem."""


@dataclass
class Views:
    """One split: images composited over the background, poses, intrinsics."""

    names: list[str]
    images: np.ndarray  # [n, h, w, 3] float32 linear, composited over the background
    alphas: np.ndarray | None  # [n, h, w] float32 or None
    poses: np.ndarray  # [n, 4, 4] OpenGL camera-to-world
    cams: list[Pinhole]
    depth_files: list[str | None] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class SceneData:
    root: Path
    layout: str  # "nerflab", "blender" or "nerfstudio"
    splits: dict[str, Views]
    box: SceneBox
    background: tuple[float, float, float]
    has_alpha: bool
    fingerprint: str
    meta: dict  # the dataset's meta.json when present (synth truth: view dependence, AABB, ...)
    downscale: int = 1


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise DatasetError(f"{path}: cannot read: {e}") from e
    except ValueError as e:
        raise DatasetError(f"{path}: not valid JSON: {e}") from e


def _intrinsics(meta: dict, frame: dict, w: int, h: int, where: str) -> Pinhole:
    src = {**meta, **{k: v for k, v in frame.items() if k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x")}}
    if "fl_x" in src:
        fl_x = float(src["fl_x"])
        fl_y = float(src.get("fl_y", fl_x))
    elif "camera_angle_x" in src:
        fl_x = fl_y = 0.5 * w / math.tan(0.5 * float(src["camera_angle_x"]))
    else:
        raise DatasetError(f"{where}: no intrinsics (need fl_x/fl_y or camera_angle_x)")
    cx = float(src.get("cx", w / 2.0))
    cy = float(src.get("cy", h / 2.0))
    if "w" in src and "h" in src and (int(src["w"]), int(src["h"])) != (w, h):
        sx, sy = w / float(src["w"]), h / float(src["h"])
        fl_x, fl_y, cx, cy = fl_x * sx, fl_y * sy, cx * sx, cy * sy
    return Pinhole(fl_x, fl_y, cx, cy, w, h)


def _image_path(root: Path, file_path: str) -> Path:
    p = root / file_path
    if p.suffix == "" or not p.exists():
        for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
            q = p.with_name(p.name + ext) if p.suffix == "" else p.with_suffix(ext)
            if q.exists():
                return q
    return p


def _load_rgba(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if not path.is_file():
        raise DatasetError(f"{path}: image not found")
    try:
        img = read_png(path)
    except Exception as e:
        raise DatasetError(f"{path}: cannot read image: {e}") from e
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, -1)
    rgb = linear_from_srgb(img[..., :3]).astype(np.float32)
    alpha = img[..., 3].astype(np.float32) if img.shape[-1] == 4 else None
    return rgb, alpha


def _downscale(x: np.ndarray, k: int) -> np.ndarray:
    """Box-filter downscale of ``[h, w, ...]`` by ``k`` (cropping to a multiple of k)."""
    if k == 1:
        return x
    h, w = (x.shape[0] // k) * k, (x.shape[1] // k) * k
    x = x[:h, :w]
    return x.reshape(h // k, k, w // k, k, *x.shape[2:]).mean(axis=(1, 3))


def _frames_by_split(root: Path) -> tuple[str, dict, dict[str, list[dict]]]:
    """(layout, top-level meta, {split: frames})."""
    tj = root / "transforms.json"
    if tj.is_file():
        meta = _read_json(tj)
        frames = meta.get("frames")
        if not isinstance(frames, list) or not frames:
            raise DatasetError(f"{tj}: no frames")
        by_path = {f.get("file_path"): f for f in frames}
        lists = {s: meta.get(f"{s}_filenames") for s in ("train", "val", "test")}
        if lists["train"] is not None:
            layout = "nerflab" if "aabb" in meta else "nerfstudio"
            out = {}
            for s, names in lists.items():
                missing = [n for n in (names or []) if n not in by_path]
                if missing:
                    raise DatasetError(f"{tj}: {s}_filenames lists frames that are not in frames: {missing[:3]}")
                out[s] = [by_path[n] for n in (names or [])]
            return layout, meta, out
        if all("split" in f for f in frames):
            return "nerfstudio", meta, {s: [f for f in frames if f["split"] == s] for s in ("train", "val", "test")}
        test = [f for i, f in enumerate(frames) if i % 8 == 0]
        val = [f for i, f in enumerate(frames) if i % 8 == 1]
        train = [f for i, f in enumerate(frames) if i % 8 not in (0, 1)]
        return "nerfstudio", meta, {"train": train, "val": val, "test": test}
    if (root / "transforms_train.json").is_file():
        out, meta = {}, {}
        for s in ("train", "val", "test"):
            p = root / f"transforms_{s}.json"
            if p.is_file():
                m = _read_json(p)
                meta = meta or {k: v for k, v in m.items() if k != "frames"}
                out[s] = m.get("frames", [])
            else:
                out[s] = []
        return "blender", meta, out
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    raise DatasetError(f"{root}: no transforms.json or transforms_train.json; not a dataset directory")


def _box_from_cameras(poses: np.ndarray, near: float, far: float) -> SceneBox:
    """Cube around the least-squares point nearest all optical axes (see module docstring)."""
    o = poses[:, :3, 3]
    d = -poses[:, :3, 2]
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for oi, di in zip(o, d):
        p = np.eye(3) - np.outer(di, di)
        a += p
        b += p @ oi
    centre = np.linalg.lstsq(a, b, rcond=None)[0]
    dist = float(np.median(np.linalg.norm(o - centre, axis=1)))
    half = max(far - dist, 0.5 * (far - near), 1e-6)
    return SceneBox(tuple((centre - half).tolist()), tuple((centre + half).tolist()))


def load_dataset(root: str | Path, cfg: DataConfig = DataConfig(), splits=("train", "val", "test")) -> SceneData:
    """Read a dataset directory (any supported layout) into :class:`SceneData`."""
    root = Path(root)
    if cfg.downscale not in (1, 2, 4, 8, 16):
        raise DatasetError(f"downscale must be 1, 2, 4, 8 or 16, got {cfg.downscale}")
    layout, meta, frames = _frames_by_split(root)
    if not frames.get("train"):
        raise DatasetError(f"{root}: the dataset has no training views")
    h = hashlib.sha256()
    for name in ("transforms.json", "transforms_train.json", "transforms_val.json", "transforms_test.json"):
        if (root / name).is_file():
            h.update((root / name).read_bytes())
    loaded: dict[str, Views] = {}
    has_alpha = None
    shape = None
    for s in splits:
        fs = frames.get(s, [])
        if s == "train" and cfg.n_train_images is not None:
            if not 0 < cfg.n_train_images <= len(fs):
                raise DatasetError(f"{root}: n_train_images={cfg.n_train_images} but the dataset has {len(fs)} "
                                   "training views")
            fs = fs[: cfg.n_train_images]
        imgs, alphas, poses, cams, names, depths = [], [], [], [], [], []
        for f in fs:
            if "file_path" not in f or "transform_matrix" not in f:
                raise DatasetError(f"{root}: a frame lacks file_path or transform_matrix")
            path = _image_path(root, f["file_path"])
            rgb, alpha = _load_rgba(path)
            h.update(path.read_bytes())
            if alpha is None and f.get("mask_path"):
                mask_path = root / f["mask_path"]
                if not mask_path.is_file():
                    raise DatasetError(f"{mask_path}: mask not found")
                alpha = read_png(mask_path)[..., 0]  # masks are coverage values, not sRGB-encoded
            if shape is None:
                shape = rgb.shape
            if has_alpha is None:
                has_alpha = alpha is not None
            pose = np.asarray(f["transform_matrix"], np.float64)
            if pose.shape != (4, 4) or not np.isfinite(pose).all():
                raise DatasetError(f"{root}: frame {f['file_path']}: transform_matrix must be a finite 4x4 matrix")
            cam = _intrinsics(meta, f, rgb.shape[1], rgb.shape[0], f"{root}: frame {f['file_path']}")
            a = alpha if alpha is not None else np.ones(rgb.shape[:2], np.float32)
            premult = np.concatenate([rgb * a[..., None], a[..., None]], -1)
            premult = _downscale(premult, cfg.downscale)
            k = cfg.downscale
            if k > 1:
                cam = Pinhole(cam.fl_x / k, cam.fl_y / k, cam.cx / k, cam.cy / k, premult.shape[1], premult.shape[0])
            imgs.append(premult)
            poses.append(pose)
            cams.append(cam)
            names.append(f["file_path"])
            depths.append(f.get("depth_file_path"))
        if not imgs:
            loaded[s] = Views([], np.zeros((0, 1, 1, 3), np.float32), None, np.zeros((0, 4, 4)), [], [])
            continue
        if len({im.shape for im in imgs}) != 1:
            raise DatasetError(f"{root}: split {s!r} mixes image sizes {sorted({im.shape[:2] for im in imgs})}")
        premult = np.stack(imgs)
        loaded[s] = Views(names, premult[..., :3], premult[..., 3] if has_alpha else None, np.stack(poses), cams, depths)
    if cfg.background in ("auto", "learned"):  # learned: targets as auto; the model adds its background
        bg = (1.0, 1.0, 1.0) if has_alpha else (0.0, 0.0, 0.0)
    else:
        bg = (1.0, 1.0, 1.0) if cfg.background == "white" else (0.0, 0.0, 0.0)
    for v in loaded.values():
        if v.alphas is not None and len(v):
            v.images = (v.images + (1.0 - v.alphas[..., None]) * np.asarray(bg, np.float32)).astype(np.float32)
    ds_meta = _read_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    aabb = meta.get("aabb") or ds_meta.get("aabb")
    if aabb is not None:
        box = SceneBox(tuple(map(float, aabb[0])), tuple(map(float, aabb[1]))).padded(cfg.box_padding)
    else:
        near = float(meta.get("near", BLENDER_NEAR_FAR[0]))
        far = float(meta.get("far", BLENDER_NEAR_FAR[1]))
        box = _box_from_cameras(loaded["train"].poses, near, far)
    return SceneData(root, layout, loaded, box, bg, bool(has_alpha), h.hexdigest()[:16], ds_meta, cfg.downscale)


def view_rays(pose: np.ndarray, cam: Pinhole) -> tuple[torch.Tensor, torch.Tensor]:
    """World rays ``(origins, dirs)`` ``[h, w, 3]`` float32 through the pixel centres."""
    r = pixel_rays_opengl(pose, cam)
    return torch.from_numpy(r.origins.astype(np.float32)), torch.from_numpy(r.directions.astype(np.float32))


def ray_pool(views: Views) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All pixels of a split as flat tensors: origins, dirs ``[n, 3]`` and target rgb ``[n, 3]``."""
    os_, ds_ = [], []
    for pose, cam in zip(views.poses, views.cams):
        o, d = view_rays(pose, cam)
        os_.append(o.reshape(-1, 3))
        ds_.append(d.reshape(-1, 3))
    rgb = torch.from_numpy(views.images.reshape(-1, 3).astype(np.float32))
    return torch.cat(os_), torch.cat(ds_), rgb
