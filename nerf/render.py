"""Render a trained run: held-out test views or a spiral path, written as PNG, EXR and depth.

Output (``OUT``)::

    r_000.png        sRGB of the linear RGB composited over the run's background
    r_000.exr        linear R G B (composited), A (opacity), Z (z-depth, 0 where opacity < 0.5)
    r_000_depth.npy  float32 [h, w] z-depth along the optical axis (world units)
    r_000_opacity.png accumulated opacity
    render.json      cameras, timings, what was rendered

``OUT`` is written through a staging directory renamed into place, under
:func:`~pipeline.core.fsutil.directory_lock` (a second render into the same ``OUT`` is refused at once,
naming the holder); an ``OUT`` that is a file is refused before anything is read.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.core import imageio
from pipeline.core.conventions import look_at_opengl, z_from_ray_t
from pipeline.core.fsutil import atomic_directory, directory_lock, refuse_non_directory, write_json_atomic
from pipeline.core.machine import check_memory

from . import rundir
from .data import DatasetError, load_dataset
from .precision import autocast_factory, resolve_precision
from .renderer import render_view
from .rundir import RunDirError, load_run
from .trainer import chunk_memory_bytes

OPACITY_FOR_DEPTH = 0.5


def spiral_poses(poses: np.ndarray, centre: np.ndarray, n: int, turns: float = 1.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``n`` cameras circling ``centre`` at the training cameras' median radius and elevation."""
    rel = poses[:, :3, 3] - centre
    radius = float(np.median(np.linalg.norm(rel, axis=1)))
    up = np.asarray(up, np.float64)
    elev = float(np.median(np.arcsin(np.clip(rel @ up / np.linalg.norm(rel, axis=1), -1, 1))))
    out = []
    for k in range(n):
        phi = 2 * np.pi * turns * k / n
        el = elev + 0.15 * np.sin(2 * np.pi * k / n)
        eye = centre + radius * np.array([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)])
        out.append(look_at_opengl(eye, centre, up))
    return np.stack(out)


def render_run(run_dir: str | Path, out_dir: str | Path, split: str = "test", path: str | None = None,
               n_frames: int = 40, data_dir: str | Path | None = None, limit: int | None = None,
               progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``split`` views (or ``path="spiral"``) of a trained run into ``out_dir`` atomically, holding
    its lock (see the module docstring)."""
    out_dir = refuse_non_directory(out_dir)
    with directory_lock(out_dir, "render output"):
        return _render_locked(run_dir, out_dir, split, path, n_frames, data_dir, limit, progress)


def _render_locked(run_dir: str | Path, out_dir: Path, split: str, path: str | None, n_frames: int,
                   data_dir: str | Path | None, limit: int | None, progress: Callable[[int, int], None] | None) -> dict:
    """:func:`render_run` once the lock of ``out_dir`` is held."""
    if rundir.has_config(Path(run_dir)):  # refused before the weights are read (load_run names a bad run dir)
        saved = rundir.read_config(Path(run_dir))
        check_memory(chunk_memory_bytes(saved), f"rendering chunks of {saved.train.chunk_rays} rays",
                     allow=saved.train.allow_large_memory)
    cfg, model, ckpt, meta = load_run(run_dir)
    device = model.background.device
    precision, _ = resolve_precision(cfg.train.precision, device)
    autocast = autocast_factory(precision, device)
    data = load_dataset(data_dir or meta["data_dir"], cfg.data, splits=("train", split) if path is None else ("train",))
    if path == "spiral":
        train = data.splits["train"]
        centre = (np.array(model.box.lo) + np.array(model.box.hi)) / 2  # the box the run was trained in
        poses = spiral_poses(train.poses, centre, n_frames)
        cams = [train.cams[0]] * len(poses)
        names = [f"spiral_{k:03d}" for k in range(len(poses))]
    elif path is not None:
        raise RunDirError(f"unknown camera path {path!r} (supported: spiral)")
    else:
        views = data.splits[split]
        if not len(views):
            raise DatasetError(f"{data.root}: the dataset has no {split!r} views to render")
        poses, cams = views.poses, views.cams
        names = [Path(n).stem for n in views.names]
    if limit is not None:
        poses, cams, names = poses[:limit], cams[:limit], names[:limit]
    times = []
    with atomic_directory(out_dir) as tmp:
        for k, (pose, cam, name) in enumerate(zip(poses, cams, names)):
            t0 = time.perf_counter()
            out = render_view(model, pose, cam, cfg.train.chunk_rays, autocast)
            times.append(time.perf_counter() - t0)
            rgb = out["rgb"].numpy()
            acc = out["opacity"].numpy()
            z = z_from_ray_t(out["depth"].numpy(), cam)
            z = np.where(acc >= OPACITY_FOR_DEPTH, z, 0.0).astype(np.float32)
            imageio.write_png(tmp / f"{name}.png", imageio.srgb_from_linear(rgb))
            imageio.write_png(tmp / f"{name}_opacity.png", np.clip(acc, 0, 1))
            np.save(tmp / f"{name}_depth.npy", z)
            imageio.write_exr(tmp / f"{name}.exr", {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2],
                                                    "A": acc, "Z": z})
            if progress:
                progress(k + 1, len(poses))
        info = {"run_dir": str(run_dir), "split": split if path is None else None, "path": path,
                "frames": [{"name": n, "transform_matrix": p.tolist(), "fl_x": c.fl_x, "fl_y": c.fl_y,
                            "cx": c.cx, "cy": c.cy, "w": c.w, "h": c.h} for n, p, c in zip(names, poses, cams)],
                "render_s_per_view": times, "render_s_median": float(np.median(times)) if times else None,
                "checkpoint_step": ckpt["step"], "precision": precision,
                "depth": f"z_depth along the optical axis, world units; 0 where opacity < {OPACITY_FOR_DEPTH}",
                "background": list(data.background)}
        write_json_atomic(tmp / "render.json", info)
    return info
