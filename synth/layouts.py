"""Write a rendered dataset the way data from elsewhere arrives: no AABB, no meta.json, no truth.

``layout="nerflab"`` is the full dataset (see :mod:`synth.dataset`). The foreign layouts carry
only what other tools write, so that the nerf and pose stages take the same code path as on a
user's data:

``blender``     the original NeRF-synthetic layout, exactly (:func:`write_blender_layout`);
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


def _frames_by_split(transforms: dict) -> dict[str, list[dict]]:
    by_path = {f["file_path"]: f for f in transforms["frames"]}
    return {s: [by_path[n] for n in transforms[f"{s}_filenames"]] for s in ("train", "val", "test")}


def write_blender_layout(src: Path, dst: Path) -> None:
    """Copy the nerflab dataset ``src`` into ``dst`` in the NeRF-synthetic layout, exactly::

    transforms_train.json  transforms_val.json  transforms_test.json
        {"camera_angle_x": ..., "frames": [{"file_path": "./train/r_0",
         "rotation": 0.0, "transform_matrix": OpenGL camera-to-world}]}
    train/r_0.png ...      RGBA PNG (sRGB, straight alpha), extension-less file_path
    """
    t = json.loads((src / "transforms.json").read_text())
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
