"""Write a rendered dataset the way data from elsewhere arrives: no AABB, no meta.json, no truth.

``layout="nerflab"`` is the full dataset (see :mod:`synth.dataset`). The foreign layouts carry
only what other tools write, so that the nerf and pose stages take the same code path as on a
user's data:

``blender``     the original NeRF-synthetic layout, exactly (:func:`write_blender_layout`); a
                multi-scale dataset as mip-NeRF's multi-scale Blender (with its metadata.json);
``nerfstudio``  what nerfstudio's ``ns-process-data`` writes, read by its parser without a flag
                (:func:`write_nerfstudio_layout`);
``images``      a bare folder of opaque RGB images (``images/r_000.png``; transparent renders are
                composited over white), with nothing that says where the cameras were; with a
                JPEG quality, ``images/r_000.jpg`` encoded at it (4:2:0 chroma, as a phone writes
                them; :func:`write_image_folder`);
``capture``     what a phone gives, and the truth apart: ``images/r_000.jpg`` (or PNG) as in
                ``images``, and ``truth/``, the full nerflab dataset of the same views
                (transforms.json with the true cameras, meta.json with every artefact's true
                parameters, depth, masks, EXR) for scoring; the stages read ``truth/`` only when
                told to (``nerflab pose --truth``).

All keep one hidden file, ``.nerflab-synth.json`` (the fingerprint, so that an unchanged dataset
is not rendered again); no stage reads it. Entry point: :func:`write_layout`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from pipeline.core.fsutil import write_json_atomic
from synth.multiscale import DOLLY_DIR, DOLLY_FILE

Layout = Literal["nerflab", "blender", "nerfstudio", "images", "capture"]
LAYOUTS: tuple[str, ...] = ("nerflab", "blender", "nerfstudio", "images", "capture")
NERFSTUDIO_KEYS = (
    "camera_model",
    "fl_x",
    "fl_y",
    "cx",
    "cy",
    "w",
    "h",
    "k1",
    "k2",
    "k3",
    "k4",
    "p1",
    "p2",
    "aabb_scale",
    "is_fisheye",
)
TRUTH_DIR = "truth"  # the capture layout's full dataset
MARKER = ".nerflab-synth.json"  # fingerprint of a foreign-layout dataset; read by synth only
# mip-NeRF's metadata.json: the lists each split holds, one entry a frame
METADATA_KEYS = (
    "file_path",
    "cam2world",
    "width",
    "height",
    "focal",
    "lossmult",
    "near",
    "far",
    "label",
    "pix2cam",
)


def _frames_by_split(transforms: dict) -> dict[str, list[dict]]:
    by_path = {f["file_path"]: f for f in transforms["frames"]}
    return {s: [by_path[n] for n in transforms[f"{s}_filenames"]] for s in ("train", "val", "test")}


def write_blender_layout(src: Path, dst: Path) -> None:
    """Copy the nerflab dataset ``src`` into ``dst`` in the NeRF-synthetic layout, exactly::

    transforms_train.json  transforms_val.json  transforms_test.json
        {"camera_angle_x": ..., "frames": [{"file_path": "./train/r_0",
         "rotation": 0.0, "transform_matrix": OpenGL camera-to-world}]}
    train/r_0.png ...      RGBA PNG (sRGB, straight alpha), extension-less file_path

    A multi-scale dataset (frames with ``scale``) is written by :func:`write_multiscale_blender`.
    """
    t = json.loads((src / "transforms.json").read_text())
    if any("scale" in f for f in t["frames"]):
        write_multiscale_blender(src, dst, t)
        return
    for split, frames in _frames_by_split(t).items():
        (dst / split).mkdir(parents=True, exist_ok=True)
        out = []
        for k, f in enumerate(frames):
            shutil.copyfile(src / f["file_path"], dst / split / f"r_{k}.png")
            out.append(
                {
                    "file_path": f"./{split}/r_{k}",
                    "rotation": 0.0,
                    "transform_matrix": f["transform_matrix"],
                }
            )
        write_json_atomic(
            dst / f"transforms_{split}.json", {"camera_angle_x": t["camera_angle_x"], "frames": out}
        )


def _level(file_path: str) -> tuple[str, int]:
    """``("r_000", k)`` of ``images/r_000_d{k}.png`` (``k = 0`` without a suffix)."""
    stem = Path(file_path).stem
    base, sep, k = stem.rpartition("_d")
    return (base, int(k)) if sep and k.isdigit() else (stem, 0)


def _near_far(meta: dict, pose: list) -> tuple[float, float]:
    """Ray bounds of one camera: its distances to the object's bounding sphere (the aabb's centre,
    ``scene_radius``; near at least 1 % of the distance to the centre); the clip range of all
    geometry where the background is visible or background meshes stand outside that sphere."""
    background = meta["background"]["visible"] or any(
        m["role"] == "background" for m in meta["scene"]["meshes"]
    )
    if background:
        return tuple(meta["near_far_clip"])
    lo, hi = np.asarray(meta["aabb"], np.float64)
    d = float(np.linalg.norm(np.asarray(pose, np.float64)[:3, 3] - 0.5 * (lo + hi)))
    r = float(meta["scene_radius"])
    return max(d - r, 0.01 * d), d + r


def _pix2cam(fl_x: float, fl_y: float, cx: float, cy: float) -> list:
    """mip-NeRF's ``pix2cam``: pixel ``(x, y, 1)`` to an OpenGL camera direction (z = -1)."""
    return [[1.0 / fl_x, 0.0, -cx / fl_x], [0.0, -1.0 / fl_y, cy / fl_y], [0.0, 0.0, -1.0]]


def write_multiscale_blender(src: Path, dst: Path, t: dict) -> None:
    """Copy the multi-scale nerflab dataset ``src`` (transforms ``t``) into ``dst`` as mip-NeRF's
    multi-scale Blender::

        transforms_{train,val,test}.json  camera_angle_x (every scale's); frames with file_path
            (./train/r_0, ./train/r_0_d1 ...: view-major, as mip-NeRF orders them),
            transform_matrix, w h fl_x fl_y cx cy, scale, lossmult, rotation
        train/r_0.png  train/r_0_d1.png ...   RGBA PNG (sRGB, straight alpha)
        metadata.json   mip-NeRF's: per split, lists file_path (train/r_0_d1.png), cam2world,
                        width, height, focal, lossmult, near, far, label (k), pix2cam
        dolly/, transforms_dolly.json         the dolly, as in the nerflab layout
    """
    meta = json.loads((src / "meta.json").read_text())
    keys = ("transform_matrix", "w", "h", "fl_x", "fl_y", "cx", "cy", "scale", "lossmult")
    metadata = {}
    for split, frames in _frames_by_split(t).items():
        (dst / split).mkdir(parents=True, exist_ok=True)
        index: dict[str, int] = {}  # view -> its number in the split (full-scale frames first)
        for f in frames:
            index.setdefault(_level(f["file_path"])[0], len(index))
        out, lists = [], {k: [] for k in METADATA_KEYS}
        for f in sorted(frames, key=lambda f: (index[_level(f["file_path"])[0]], f["scale"])):
            view, level = _level(f["file_path"])
            name = f"r_{index[view]}" + (f"_d{level}" if level else "")
            shutil.copyfile(src / f["file_path"], dst / split / f"{name}.png")
            out.append(
                {"file_path": f"./{split}/{name}", "rotation": 0.0, **{k: f[k] for k in keys}}
            )
            near, far = _near_far(meta, f["transform_matrix"])
            row = {
                "file_path": f"{split}/{name}.png",
                "cam2world": f["transform_matrix"],
                "width": f["w"],
                "height": f["h"],
                "focal": f["fl_x"],
                "lossmult": f["lossmult"],
                "near": near,
                "far": far,
                "label": level,
                "pix2cam": _pix2cam(f["fl_x"], f["fl_y"], f["cx"], f["cy"]),
            }
            for k, v in row.items():
                lists[k].append(v)
        metadata[split] = lists
        write_json_atomic(
            dst / f"transforms_{split}.json", {"camera_angle_x": t["camera_angle_x"], "frames": out}
        )
    write_json_atomic(dst / "metadata.json", metadata)
    if (src / DOLLY_DIR).is_dir():
        shutil.copytree(src / DOLLY_DIR, dst / DOLLY_DIR)
        shutil.copyfile(src / DOLLY_FILE, dst / DOLLY_FILE)


def write_nerfstudio_layout(src: Path, dst: Path) -> None:
    """Copy the nerflab dataset ``src`` (synth's output, format 2: its depth PNGs are already in
    nerfstudio's unit) into ``dst`` as ns-process-data writes it::

        transforms.json   fl_x fl_y cx cy w h, camera_model (+ k1..k4 p1 p2), applied_transform
                          (identity: synth's world is the original frame), aabb_scale,
                          depth_unit_scale_factor (the PNGs' unit), the split lists; frames with
                          file_path, transform_matrix, mask_path, depth_file_path
        images/r_000.png  RGBA PNG (sRGB, straight alpha)
        masks/r_000.png   8-bit object mask
        depth/r_000.png   16-bit z-depth in millimetres (nerfstudio's default unit), 0 = no
                          surface (:mod:`pipeline.core.depthio`; a deeper scene gets a coarser
                          recorded unit)
    """
    t = json.loads((src / "transforms.json").read_text())
    for sub in ("images", "masks", "depth"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
    frames = []
    for f in t["frames"]:
        name = Path(f["file_path"]).stem
        shutil.copyfile(src / f["file_path"], dst / "images" / f"{name}.png")
        shutil.copyfile(src / f["mask_path"], dst / "masks" / f"{name}.png")
        shutil.copyfile(src / f["depth_file_path"], dst / "depth" / f"{name}.png")
        frames.append(
            {
                "file_path": f"images/{name}.png",
                "transform_matrix": f["transform_matrix"],
                "mask_path": f"masks/{name}.png",
                "depth_file_path": f"depth/{name}.png",
            }
        )
    out = {k: t[k] for k in NERFSTUDIO_KEYS if k in t}
    out.update(
        {
            "applied_transform": np.eye(4)[:3].tolist(),
            "depth_unit_scale_factor": t["depth_unit_scale_factor"],
            "frames": frames,
        }
    )
    for s in ("train", "val", "test"):
        out[f"{s}_filenames"] = [f"images/{Path(n).stem}.png" for n in t[f"{s}_filenames"]]
    write_json_atomic(dst / "transforms.json", out)


def write_image_folder(src: Path, dst: Path, jpeg_quality: int | None = None) -> None:
    """Copy the views of ``src`` as opaque RGB PNGs (or JPEGs at ``jpeg_quality``) into
    ``dst/images`` (in view order, all splits)."""
    t = json.loads((src / "transforms.json").read_text())
    (dst / "images").mkdir(parents=True, exist_ok=True)
    for f in t["frames"]:
        name = Path(f["file_path"]).name
        white = src / f.get("white_file_path", f["file_path"])
        if jpeg_quality is None:
            shutil.copyfile(white, dst / "images" / name)
        else:
            with Image.open(white) as im:
                im.convert("RGB").save(
                    dst / "images" / f"{Path(name).stem}.jpg",
                    format="JPEG",
                    quality=jpeg_quality,
                    subsampling="4:2:0",
                )


def write_layout(
    layout: str, src: Path, dst: Path, fingerprint: str, jpeg_quality: int | None = None
) -> None:
    """Write the foreign ``layout`` of the nerflab dataset ``src`` into ``dst`` (an empty
    directory); the capture layout moves ``src`` itself to ``dst/truth``."""
    if layout == "capture":
        write_image_folder(src, dst, jpeg_quality)
        shutil.move(str(src), str(dst / TRUTH_DIR))
    elif layout == "images":
        write_image_folder(src, dst, jpeg_quality)
    elif layout == "nerfstudio":
        write_nerfstudio_layout(src, dst)
    else:
        write_blender_layout(src, dst)
    write_json_atomic(
        dst / MARKER,
        {"stage": "synth", "layout": layout, "fingerprint": fingerprint, "complete": True},
    )
