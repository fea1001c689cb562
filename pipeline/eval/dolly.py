"""The dolly flicker score: a run rendered along the dataset's dolly and compared with its truth.

A multi-scale dataset (``nerflab synth --multiscale``) holds ``transforms_dolly.json``: a camera
moving from far to near towards the scene with the ground truth rendered at every frame. A field
that aliases shimmers as its pixel footprint shrinks; :func:`pipeline.core.metrics.flicker` of the
renders over the truth's own flicker (``flicker_ratio``, 1 for a render as steady as the truth)
says how much. Both are sRGB images composited over the run's background, at the run's downscale.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from nerf.components.rays import render_view
from nerf.data.loader import downscale_image
from pipeline.core import metrics
from pipeline.core.conventions import checked_world_from_cam, intrinsics_from_json
from pipeline.core.errors import DatasetError
from pipeline.core.fsutil import read_json_object
from pipeline.core.imageio import linear_from_srgb, read_image, srgb_from_linear
from synth.multiscale import DOLLY_FILE

log = logging.getLogger(__name__)


def _frame_image(root: Path, f: dict, where: str) -> Path:
    p = root / f["file_path"]
    if not p.is_file() and p.with_name(p.name + ".png").is_file():
        p = p.with_name(p.name + ".png")
    if not p.is_file():
        raise DatasetError(f"{where}: image {p} not found")
    return p


def truth_frame(path: Path, background: np.ndarray, k: int) -> tuple[np.ndarray, tuple[int, int]]:
    """``[h, w, 3]`` sRGB truth of a dolly frame composited over ``background`` (linear) in linear
    space, box-downscaled by ``k``, and the image's own ``(w, h)``."""
    img = read_image(path)
    rgb = linear_from_srgb(img[..., :3])
    if img.shape[-1] == 4:
        a = img[..., 3:4]
        rgb = rgb * a + (1.0 - a) * background
    return srgb_from_linear(downscale_image(rgb, k)), (img.shape[1], img.shape[0])


def dolly_flicker(
    model: torch.nn.Module,
    data_root: Path,
    downscale: int,
    chunk: int,
    autocast=None,
    pose_map=None,
) -> dict | None:
    """``{"flicker", "flicker_truth", "flicker_ratio", "dolly_frames"}`` of the dataset's dolly
    (None when it has none); ``pose_map`` (a :class:`pipeline.core.sim3.Sim3`) takes its true
    cameras into the model's frame."""
    path = Path(data_root) / DOLLY_FILE
    if not path.is_file():
        return None
    meta = read_json_object(path, DatasetError)
    frames = meta.get("frames") or []
    if len(frames) < 2:
        raise DatasetError(f"{path}: a dolly needs 2 or more frames, got {len(frames)}")
    bg = model.background.detach().cpu().numpy().astype(np.float64)
    preds, truths = [], []
    for i, f in enumerate(frames):
        where = f"{path}: frame {i}"
        truth, (w, h) = truth_frame(_frame_image(path.parent, f, where), bg, downscale)
        cam = intrinsics_from_json(meta, f, w, h, where)
        cam = cam.downscaled(downscale) if downscale > 1 else cam
        pose = checked_world_from_cam(f["transform_matrix"], where)
        if pose_map is not None:
            pose = pose_map.apply_pose(pose[None])[0]
        out = render_view(model, pose, cam, chunk, autocast)
        preds.append(srgb_from_linear(out["rgb"].numpy()))
        truths.append(truth)
    pred, truth = metrics.flicker(np.stack(preds)), metrics.flicker(np.stack(truths))
    log.info("dolly: %d frames, flicker %.4f (truth %.4f)", len(frames), pred, truth)
    return {
        "flicker": pred,
        "flicker_truth": truth,
        "flicker_ratio": pred / max(truth, 1e-12),
        "dolly_frames": len(frames),
    }
