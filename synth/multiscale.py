"""The multi-scale benchmark: mip-NeRF's multi-scale Blender, each scale rendered, not downsampled.

Every view is rendered at the scales ``s = 2^k``, ``k = 0..3`` (full, 1/2, 1/4, 1/8 resolution) with
the same camera: a film of ``w // s x h // s`` pixels, intrinsics ``fl_x / s, fl_y / s, cx / s,
cy / s``, the box reconstruction filter and the view's spp per pixel at every scale, so a pixel at
scale ``s`` is the mean radiance over its footprint (``s x s`` full-scale pixels): anti-aliased
truth, not a decimated full image. ``w`` and ``h`` must be divisible by 8, so that a coarse pixel
covers exactly ``s x s`` full-scale pixels and every film stays centred on the principal point.

Names (mip-NeRF's): ``images/r_000.png`` (``k = 0``) and ``images/r_000_d{k}.png``, the same in
``masks/`` and ``depth/``. Every file is a frame of transforms.json with its own ``w h fl_x fl_y cx
cy``, ``scale`` ``s`` and ``lossmult`` ``s^2``: mip-NeRF's per-pixel loss weight (an image at scale
``s`` has ``1/s^2`` the pixels, so every scale weighs the same in the loss).

Rig (:func:`synth.rig.two_orbit_poses`): even views at the camera radius, odd views at
``far_factor`` (2) times it. Dolly: :data:`DOLLY_FRAMES` full-scale frames of one camera moving from
:data:`DOLLY_FROM` to :data:`DOLLY_TO` times the radius towards the target along view 0's direction,
in ``dolly/`` and ``transforms_dolly.json`` (Blender format), in no split; its frames share one
seed, so the path tracer's noise does not flicker (metric: :func:`pipeline.core.metrics.flicker`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from pipeline.core import imageio
from pipeline.core.conventions import DOLLY_FILE, DOLLY_FROM, DOLLY_TO, Pinhole

SCALES = (1, 2, 4, 8)  # pixel footprints; scale 2^k is written with the suffix _d{k}
NAMING = "_d{k}: 1/2^k"
DIVISOR = SCALES[-1]  # w and h must be multiples of the coarsest scale
DOLLY_FRAMES = 24
DOLLY_DIR = "dolly"


def level_name(name: str, level: int) -> str:
    """``r_000`` at level ``k``: itself at ``k = 0``, else ``r_000_d{k}`` (mip-NeRF's suffix)."""
    return name if level == 0 else f"{name}_d{level}"


def scale_camera(cam: Pinhole, level: int) -> Pinhole:
    """The camera of level ``k``: the full-scale one with every intrinsic divided by ``2^k``."""
    return cam.downscaled(2**level)


def intrinsics_json(cam: Pinhole) -> dict:
    return {"w": cam.w, "h": cam.h, "fl_x": cam.fl_x, "fl_y": cam.fl_y, "cx": cam.cx, "cy": cam.cy}


def scale_keys(cam: Pinhole, level: int) -> dict:
    """Per-frame keys of level ``k``: its intrinsics, ``scale`` ``2^k``, ``lossmult`` ``4^k``."""
    s = 2**level
    return {**intrinsics_json(scale_camera(cam, level)), "scale": s, "lossmult": s * s}


def scale_frame(name: str, level: int, pose: np.ndarray, cam: Pinhole, split: str) -> dict:
    """transforms.json's frame of view ``name`` at level ``k >= 1`` (``cam``: the full-scale)."""
    n = level_name(name, level)
    return {
        "file_path": f"images/{n}.png",
        "transform_matrix": np.asarray(pose).tolist(),
        **scale_keys(cam, level),
        "mask_path": f"masks/{n}.png",
        "depth_npy_path": f"depth/{n}.npy",
        "depth_file_path": f"depth/{n}.png",
        "split": split,
    }


def split_filenames(splits: dict[str, list[int]], names: list[str], levels: int) -> dict:
    """Each split's image files, every level of its views: level 0 of every view first, then
    level 1, ... (the order of transforms.json's frames)."""
    return {
        s: [f"images/{level_name(names[i], k)}.png" for k in range(levels) for i in views]
        for s, views in splits.items()
    }


def write_scale_view(root: Path, name: str, level: int, rgba: np.ndarray, gt) -> None:
    """The files of one view at level ``k >= 1``: sRGB RGBA PNG (straight alpha), mask, depth."""
    if not np.isfinite(rgba).all():
        raise RuntimeError(f"view {name} at level {level}: the renderer produced non-finite pixels")
    n = level_name(name, level)
    imageio.write_srgb_png(root / "images" / f"{n}.png", rgba)
    imageio.write_png(root / "masks" / f"{n}.png", gt.mask.astype(np.float32))
    np.save(root / "depth" / f"{n}.npy", gt.z_depth)


def dolly_json(poses: np.ndarray, cam: Pinhole) -> dict:
    """transforms_dolly.json: Blender-layout keys, extension-less ``file_path``
    (``./dolly/r_000`` is ``dolly/r_000.png``), the full-scale intrinsics on every frame."""
    return {
        "camera_angle_x": cam.camera_angle_x,
        "frames": [
            {
                "file_path": f"./{DOLLY_DIR}/r_{t:03d}",
                "transform_matrix": np.asarray(p).tolist(),
                **intrinsics_json(cam),
            }
            for t, p in enumerate(poses)
        ],
    }


def render_dolly(renderer, poses: np.ndarray, root: Path, seed: int, progress=None) -> list[float]:
    """Render every dolly frame at ``renderer``'s film into ``root/dolly`` (all with ``seed``);
    returns the seconds of each. ``progress()`` is called after each frame."""
    (root / DOLLY_DIR).mkdir(parents=True, exist_ok=True)
    seconds = []
    for t, pose in enumerate(poses):
        t0 = time.perf_counter()
        rgba = renderer.render(pose, seed=seed)
        if not np.isfinite(rgba).all():
            raise RuntimeError(f"dolly frame {t}: the renderer produced non-finite pixels")
        imageio.write_srgb_png(root / DOLLY_DIR / f"r_{t:03d}.png", rgba)
        seconds.append(time.perf_counter() - t0)
        if progress:
            progress()
    return seconds


def fingerprint_part(far_factor: float) -> dict:
    """What the multi-scale setting adds to a dataset's fingerprint."""
    return {
        "scales": list(SCALES),
        "far_factor": far_factor,
        "dolly": [DOLLY_FRAMES, DOLLY_FROM, DOLLY_TO],
    }


def meta_block(far: np.ndarray, far_factor: float, radius: float, dolly_seed: int) -> dict:
    """meta.json's ``multiscale``: scales, naming, the two spheres' views and radii, the dolly."""
    return {
        "scales": list(SCALES),
        "naming": NAMING,
        "lossmult": "scale ** 2",
        "spp": "the view's spp per pixel at every scale",
        "far_factor": far_factor,
        "orbits": {
            "near": [int(i) for i in np.flatnonzero(~far)],
            "far": [int(i) for i in np.flatnonzero(far)],
            "near_radius": radius,
            "far_radius": far_factor * radius,
            "rule": "view i stands on the far sphere when i is odd",
        },
        "dolly": {
            "frames": DOLLY_FRAMES,
            "from_radius_factor": DOLLY_FROM,
            "to_radius_factor": DOLLY_TO,
            "file": DOLLY_FILE,
            "direction": "view 0's, from the target",
            "seed": dolly_seed,
        },
    }
