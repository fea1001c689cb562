"""Score a trained run on held-out views (in memory): the shared core of ``nerflab eval`` and the
trade-off and benchmark scripts.

Protocol: each test camera is rendered at the dataset's (downscaled) resolution (every scale of a
multi-scale split: rows carry their ``scale``, the summary's headline figures are the finest
scale's, ``by_scale`` and ``psnr_scales_mean`` / ``ssim_scales_mean`` the rest); prediction and
truth are composited over the run's background with the training rule and sRGB-encoded; PSNR and
SSIM follow :mod:`pipeline.core.metrics`. Depth (z along the optical axis, where the rendered
opacity is at least :data:`nerf.inference.OPACITY_FOR_DEPTH`) is compared with synth's exact depth
inside the true mask; opacity with the true mask (IoU). Entry point: :func:`evaluate_run`.

Appearance (captures whose exposure or white balance differ between views, which a model cannot know
for a held-out view): beside the raw PSNR each view reports

* ``psnr_affine``: the PSNR after the least-squares affine colour map (3x4: ``truth ~ A pred + b``)
  of the prediction to the truth over the whole image (an upper bound: the map sees the pixels it
  scores);
* ``psnr_lr``: the map fitted on the left half of the image (columns ``< w // 2``) and the PSNR
  scored on the right half, the protocol of NeRF-W-style evaluations (the map cannot fit what it
  does not see).

Both fit and score in the sRGB values the raw PSNR compares, the mapped prediction clipped to
[0, 1].
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from nerf.components.rays import render_view
from nerf.data.loader import load_dataset
from nerf.inference import OPACITY_FOR_DEPTH, masked_z_depth, open_run
from pipeline.core import metrics
from pipeline.core.errors import DatasetError
from pipeline.core.imageio import srgb_from_linear
from pipeline.eval.dolly import dolly_flicker

log = logging.getLogger(__name__)

PROTOCOL = {
    "colour_space": "sRGB (IEC 61966-2-1) of linear RGB clipped to [0, 1]",
    "background": (
        "prediction C + (1 - A) bg and truth c a + (1 - a) bg in linear space, "
        "bg = the run's background"
    ),
    "psnr": f"-10 log10(MSE), peak 1, capped at {metrics.PSNR_CAP} dB",
    "ssim": (
        "skimage structural_similarity, gaussian window sigma 1.5, channel_axis=-1, data_range 1"
    ),
    "depth": "z-depth where predicted opacity >= 0.5, vs synth's exact z-depth inside its mask",
    "psnr_affine": (
        "PSNR after a least-squares affine colour map (3x4) of the prediction to the truth, "
        "fitted on the whole image (sRGB, clipped to [0, 1])"
    ),
    "psnr_lr": (
        "PSNR of the right half (columns >= w // 2) after an affine colour map (3x4) fitted on "
        "the left half (NeRF-W-style appearance protocol)"
    ),
    "delta_e": (
        "mean CIE76 colour difference in CIELAB (D65) of the sRGB images; ~2.3 is just noticeable"
    ),
    "chroma_bias": "mean CIELAB chroma of the prediction minus the truth's (negative: desaturated)",
}


def fit_affine_colour(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``[4, 3]`` least-squares ``X`` with ``[pred, 1] @ X ~ truth`` over the pixels of ``[..., 3]``
    images."""
    p = np.asarray(pred, np.float64).reshape(-1, 3)
    a = np.concatenate([p, np.ones((len(p), 1))], 1)  # [n, 4]
    x, *_ = np.linalg.lstsq(a, np.asarray(truth, np.float64).reshape(-1, 3), rcond=None)
    return x


def apply_affine_colour(pred: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``[..., 3]`` ``[pred, 1] @ x`` clipped to [0, 1]."""
    p = np.asarray(pred, np.float64)
    return np.clip(p @ x[:3] + x[3], 0.0, 1.0)


def psnr_affine(pred: np.ndarray, truth: np.ndarray) -> float:
    """PSNR of ``truth`` ``[h, w, 3]`` against ``pred`` mapped by the affine colour fit to it (whole
    image)."""
    return metrics.psnr(apply_affine_colour(pred, fit_affine_colour(pred, truth)), truth)


def psnr_left_right(pred: np.ndarray, truth: np.ndarray) -> float:
    """PSNR of the right half (columns ``>= w // 2``) after the affine colour fit on the left
    half."""
    half = pred.shape[1] // 2
    x = fit_affine_colour(pred[:, :half], truth[:, :half])
    return metrics.psnr(apply_affine_colour(pred[:, half:], x), truth[:, half:])


def evaluate_run(
    run_dir: str | Path,
    checkpoint: Path | None = None,
    data_dir: str | Path | None = None,
    split: str = "test",
    limit: int | None = None,
    keep_images: bool = False,
    pose_map=None,
    allow_outside_root: bool = False,
    dolly: bool = False,
) -> dict:
    """Render and score ``split`` views. Returns ``{"views": [...], "summary": {...}, "protocol":
    ...}``.

    ``pose_map``: a :class:`pipeline.core.sim3.Sim3` taking the truth's cameras into the model's
    frame (a model trained on recovered poses); predicted depths are mapped back to the truth's
    units. ``dolly``: also score the dataset's dolly, if it has one
    (:func:`pipeline.eval.dolly.dolly_flicker`: ``flicker``, ``flicker_truth``, ``flicker_ratio``
    in the summary).
    """

    cfg, model, ckpt, meta, ac, _, _ = open_run(run_dir, checkpoint)
    data_root = Path(data_dir or meta["data_dir"])
    data_cfg = cfg.data
    if allow_outside_root:  # the run's setting, or the caller's (nerf.data.frame_paths)
        data_cfg = dataclasses.replace(data_cfg, allow_outside_root=True)
    data = load_dataset(data_root, data_cfg, splits=(split, "dolly") if dolly else (split,))
    groups = [v for v in data.at_all_scales(split) if len(v)]
    if not groups:
        raise DatasetError(f"{data_root}: the dataset has no {split!r} views to evaluate")
    rows, images, names = [], [], []
    for views in groups:
        n = len(views) if limit is None else min(limit, len(views))
        r, im = _score_group(model, cfg, ac, data, data_root, views, n, pose_map, keep_images)
        rows += r
        images += im
        names += views.names[:n]
    views = groups[0]
    finest = [r for r in rows if r["scale"] == views.scale]
    summary = {
        **_means(finest),
        "n_views": len(finest),
        "render_s_median": float(np.median([r["render_s"] for r in rows])),
        "image_size": [views.cams[0].w, views.cams[0].h],
        "checkpoint_step": ckpt["step"],
        "train_seconds": ckpt.get("elapsed_s"),
    }
    if len(groups) > 1:
        summary["by_scale"] = [
            {
                "scale": v.scale,
                "image_size": [v.cams[0].w, v.cams[0].h],
                **_means([r for r in rows if r["scale"] == v.scale]),
                "n_views": sum(r["scale"] == v.scale for r in rows),
            }
            for v in groups
        ]
        for key in ("psnr", "ssim"):
            summary[f"{key}_scales_mean"] = float(np.mean([g[key] for g in summary["by_scale"]]))
    fl = (
        dolly_flicker(model, data.splits["dolly"], cfg.train.chunk_rays, ac, pose_map)
        if dolly
        else None
    )
    if fl is not None:
        summary.update(fl)
    result = {
        "views": rows,
        "summary": summary,
        "protocol": PROTOCOL,
        "split": split,
        "frames": names,
        "config": cfg,
        "meta": meta,
    }
    if keep_images:
        result["images"] = images
    return result


MEAN_KEYS = ("psnr", "psnr_affine", "psnr_lr", "ssim", "delta_e", "chroma_bias")


def _means(rows: list[dict]) -> dict:
    """The mean of each image metric over ``rows`` (depth and mask ones over the rows that have
    them, None where none has)."""
    out = {k: float(np.mean([r[k] for r in rows])) for k in MEAN_KEYS}
    for key in ("depth_abs_rel", "depth_rmse", "mask_iou"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    return out


def _score_group(model, cfg, ac, data, data_root, views, n, pose_map, keep_images):
    """Rows (and kept images) of the first ``n`` views of one scale group."""
    rows, images = [], []
    for i in range(n):
        pose, cam = views.poses[i], views.cams[i]
        if pose_map is not None:
            pose = pose_map.apply_pose(pose[None])[0]
        t0 = time.perf_counter()
        out = render_view(model, pose, cam, cfg.train.chunk_rays, ac)
        dt = time.perf_counter() - t0
        pred = srgb_from_linear(out["rgb"].numpy())
        truth = srgb_from_linear(views.images[i])
        row = {
            "name": views.names[i],
            "scale": views.scale,
            "psnr": metrics.psnr(pred, truth),
            "psnr_affine": psnr_affine(pred, truth),
            "psnr_lr": psnr_left_right(pred, truth),
            "ssim": metrics.ssim(pred, truth),
            **metrics.colour_errors(pred, truth),
            "render_s": dt,
        }
        acc = out["opacity"].numpy()
        z = masked_z_depth(out["depth"].numpy(), acc, cam, dtype=None)
        if pose_map is not None:
            z = z / pose_map.scale
        depth_file = views.depth_files[i] if views.depth_files else None
        if depth_file and (data_root / depth_file).is_file() and data.downscale == 1:
            z_true = np.load(data_root / depth_file)
            if z_true.shape == z.shape:
                row.update(
                    {
                        f"depth_{k}": v
                        for k, v in metrics.depth_errors(
                            z, z_true, valid=acc >= OPACITY_FOR_DEPTH
                        ).items()
                    }
                )
                row["mask_iou"] = metrics.mask_iou(acc, (z_true > 0).astype(np.float32))
        elif views.alphas is not None:
            row["mask_iou"] = metrics.mask_iou(acc, views.alphas[i])
        rows.append(row)
        log.info(
            "eval: view %d of %d (%s, %dx%d): PSNR %.2f dB, rendered in %.1f s",
            i + 1,
            n,
            views.names[i],
            cam.w,
            cam.h,
            row["psnr"],
            dt,
        )
        if keep_images:
            images.append({"pred": pred, "truth": truth, "opacity": acc, "z": z})
    return rows, images
