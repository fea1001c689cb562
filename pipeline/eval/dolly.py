"""The dolly flicker score: a run rendered along the dataset's dolly and compared with its truth.

A multi-scale dataset (``nerflab synth --multiscale``) holds ``transforms_dolly.json``, read by the
loader as the split ``"dolly"``: a camera moving from far to near towards the scene with the ground
truth rendered at every frame. A field that aliases shimmers as its pixel footprint shrinks;
:func:`pipeline.core.metrics.flicker` of the renders over the truth's own flicker
(``flicker_ratio``, 1 for a render as steady as the truth) says how much. Both are sRGB images
composited over the run's background, at the run's downscale (the eval's protocol).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from nerf.components.rays import render_view
from nerf.data.loader import Views
from pipeline.core import metrics
from pipeline.core.errors import DatasetError
from pipeline.core.imageio import srgb_from_linear

log = logging.getLogger(__name__)


def dolly_flicker(
    model: torch.nn.Module, views: Views, chunk: int, autocast=None, pose_map=None
) -> dict | None:
    """``{"flicker", "flicker_truth", "flicker_ratio", "dolly_frames"}`` of the dolly ``views``
    (None when there are none); ``pose_map`` (a :class:`pipeline.core.sim3.Sim3`) takes their true
    cameras into the model's frame."""
    if not len(views):
        return None
    if len(views) < 2:
        raise DatasetError(f"the dolly needs 2 or more frames, got {len(views)} ({views.names})")
    preds = []
    for pose, cam in zip(views.poses, views.cams):
        if pose_map is not None:
            pose = pose_map.apply_pose(pose[None])[0]
        preds.append(
            srgb_from_linear(render_view(model, pose, cam, chunk, autocast)["rgb"].numpy())
        )
    pred = metrics.flicker(np.stack(preds))
    truth = metrics.flicker(srgb_from_linear(views.images))
    log.info("dolly: %d frames, flicker %.4f (truth %.4f)", len(views), pred, truth)
    return {
        "flicker": pred,
        "flicker_truth": truth,
        "flicker_ratio": pred / max(truth, 1e-12),
        "dolly_frames": len(views),
    }
