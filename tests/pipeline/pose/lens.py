"""Test helper: a synth dataset seen through a lens with distortion (made by code,
never downloaded)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from pipeline.core import imageio
from pipeline.core.conventions import Pinhole
from pipeline.core.distortion import Distortion, distorted_from_pinhole


def distorted_copy(src: Path, dst: Path, d: Distortion, sub: int = 2) -> Path:
    """``src`` (a synth dataset) rendered again through the lens ``d`` at the same fl_x, fl_y, cx,
    cy: every image, white-background image and mask is resampled (``sub x sub`` samples per pixel)
    from the pinhole render, which covers a pincushion lens (k1 > 0) of the same focal length;
    transforms.json gets the six coefficients and ``"camera_model": "OPENCV"``."""
    shutil.copytree(src, dst)
    t = json.loads((dst / "transforms.json").read_text())
    cam = Pinhole(t["fl_x"], t["fl_y"], t["cx"], t["cy"], t["w"], t["h"])
    for f in t["frames"]:
        for key in ("file_path", "white_file_path", "mask_path"):
            if not f.get(key):
                continue
            img = imageio.read_image(src / f[key])
            out = distorted_from_pinhole(img, cam, cam, d, sub=sub)
            if key == "mask_path":
                out = out[..., 0]
            imageio.write_png(dst / f[key], np.clip(out, 0, 1))
    t.update({"camera_model": "OPENCV", **d.as_json()})
    (dst / "transforms.json").write_text(json.dumps(t))
    return dst
