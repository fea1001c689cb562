"""Render a trained run: held-out test views or a camera path (:mod:`nerf.export.camera_paths`:
orbit, spiral), written as PNG, EXR and depth (:func:`render_run`); or a path frame by frame
(:func:`open_path`, for videos and the viewer).

Output (``OUT``)::

    r_000.png        sRGB of the linear RGB composited over the run's background
    r_000.exr        linear R G B (composited), A (opacity), Z (z-depth, 0 below OPACITY_FOR_DEPTH)
    r_000_depth.npy  float32 [h, w] z-depth along the optical axis (world units)
    r_000_opacity.png accumulated opacity
    render.json      cameras, timings, what was rendered

Each view is named by its image's file stem, unique within ``OUT`` (views in different folders with
the same stem keep their folders, joined by ``_``: :func:`view_stems`), never a path out of ``OUT``.

``OUT`` is written through a staging directory renamed into place, under
:func:`~pipeline.core.fsutil.directory_lock` (a second render into the same ``OUT`` is refused at
once, naming the holder); an ``OUT`` that is a file is refused before anything is read.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import numpy as np
import torch

from nerf.components.rays import render_view
from nerf.config import DataConfig
from nerf.data.loader import load_dataset
from nerf.engine import rundir
from nerf.engine.rundir import RunDirError
from nerf.export.camera_paths import PATH_KINDS, PathKind, path_poses
from nerf.inference import OPACITY_FOR_DEPTH, masked_z_depth, open_run
from nerf.types import SceneBox
from pipeline.core import imageio
from pipeline.core.conventions import Pinhole
from pipeline.core.errors import DatasetError
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    refuse_non_directory,
    write_json_atomic,
)


class PathFrame(NamedTuple):
    """One rendered camera of a path."""

    rgb: np.ndarray  # [h, w, 3] float32 linear, composited over the run's background
    opacity: np.ndarray  # [h, w] float32 accumulated opacity
    # [h, w] float32 along the optical axis, world units; 0 where opacity < OPACITY_FOR_DEPTH
    z_depth: np.ndarray
    seconds: float  # render time


@dataclass(frozen=True)
class PathRender:
    """A trained run ready to render a camera path frame by frame (:func:`open_path`)."""

    model: torch.nn.Module
    autocast: Callable | None
    chunk: int  # rays per chunk (the run's chunk_rays)
    poses: np.ndarray  # [n, 4, 4] OpenGL world_from_cam of the path
    cam: Pinhole  # the intrinsics of every frame (undistorted)
    # (near, far): the z-depths the run's box can hold seen from the path
    z_range: tuple[float, float]
    checkpoint_step: int
    precision: str

    def frame(self, k: int) -> PathFrame:
        """Frame ``k`` of the path."""
        return render_frame(self.model, self.poses[k], self.cam, self.chunk, self.autocast)

    def frames(self) -> Iterator[PathFrame]:
        return (self.frame(k) for k in range(len(self.poses)))


def render_frame(
    model: torch.nn.Module,
    pose: np.ndarray,
    cam: Pinhole,
    chunk: int,
    autocast: Callable | None = None,
) -> PathFrame:
    """One camera (``pose`` ``[4, 4]`` OpenGL ``world_from_cam``) as a :class:`PathFrame`."""
    t0 = time.perf_counter()
    out = render_view(model, pose, cam, chunk, autocast)
    acc = out["opacity"].numpy()
    z = masked_z_depth(out["depth"].numpy(), acc, cam)
    return PathFrame(out["rgb"].numpy(), acc, z, time.perf_counter() - t0)


def path_camera(cam: Pinhole, max_side: int | None = None, multiple: int = 1) -> Pinhole:
    """``cam`` without distortion, resized to at most ``max_side`` pixels per side (None: its own
    size) with both sides rounded to a ``multiple`` (video codecs want multiples of 16) and at least
    one."""
    cam = cam.undistorted
    s = 1.0 if max_side is None else min(1.0, max_side / max(cam.w, cam.h))
    w, h = (max(multiple, int(round(x * s / multiple)) * multiple) for x in (cam.w, cam.h))
    return cam if (w, h) == (cam.w, cam.h) else cam.resized(w, h)


def box_z_range(poses: np.ndarray, box: SceneBox) -> tuple[float, float]:
    """``(near, far)`` bounds of the z-depths of points in ``box`` seen from ``poses`` ``[n, 4, 4]``
    (cameras looking at the box centre): the centre's z minus / plus the box's half-diagonal."""
    centre = box.centre.numpy()
    half_diagonal = float(np.linalg.norm(np.subtract(box.hi, box.lo)) / 2)
    z_centre = np.einsum("ni,ni->n", centre - poses[:, :3, 3], -poses[:, :3, 2])
    return max(float(z_centre.min()) - half_diagonal, 1e-3 * half_diagonal), float(
        z_centre.max()
    ) + half_diagonal


# the files of one rendered view: NAME.png, NAME_opacity.png, NAME_depth.npy, NAME.exr
RENDER_SUFFIXES = (".png", "_opacity.png", "_depth.npy", ".exr")


def _data_config(data: DataConfig, allow_outside_root: bool) -> DataConfig:
    """The run's data settings, reading files outside the dataset where either allows it."""
    allow = data.allow_outside_root or allow_outside_root
    return dataclasses.replace(data, allow_outside_root=allow)


def view_stems(names: list[str], suffixes: tuple[str, ...] = ("",)) -> list[str]:
    """Unique file stems for views named by their dataset paths, each a single name (no separator,
    not ``.`` or ``..``), so ``OUT / (stem + suffix)`` stays inside ``OUT`` for every suffix.

    A view gets its file stem where no other view has that stem, else its path without the suffix,
    folders joined by ``_`` (``..`` and ``.`` dropped); a name whose files (``stem + suffix`` for
    each of ``suffixes``) another view took already gets ``-2``, ``-3``, ... appended.

    >>> view_stems(["train/r_0.png", "test/r_1.png"])
    ['r_0', 'r_1']
    >>> view_stems(["a/r.png", "b/r.png", "../s.png"])
    ['a_r', 'b_r', 's']
    >>> view_stems(["r", "r_depth"], (".png", "_depth.png"))
    ['r', 'r_depth-2']
    """
    parts = [_name_parts(n) for n in names]
    n_with = {}
    for p in parts:
        n_with[p[-1]] = n_with.get(p[-1], 0) + 1
    taken: set[str] = set()
    stems = []
    for p in parts:
        flat = "_".join(p)
        first = [p[-1], flat] if n_with[p[-1]] == 1 else [flat]
        candidates = itertools.chain(first, (f"{flat}-{k}" for k in itertools.count(2)))
        pick = next(c for c in candidates if not {c + x for x in suffixes} & taken)
        taken |= {pick + x for x in suffixes}
        stems.append(pick)
    return stems


def _name_parts(name: str) -> list[str]:
    """The folders and the suffix-less file name of a dataset path, without ``/``, ``.`` and
    ``..`` (``["view"]`` when nothing is left)."""
    parts = [p for p in Path(name).parts if p not in ("/", ".", "..")]
    if parts and Path(parts[-1]).suffix:
        parts[-1] = parts[-1][: -len(Path(parts[-1]).suffix)]
    parts = [p for p in parts if p not in ("", ".", "..")]
    return parts or ["view"]


def training_poses(
    run_dir: str | Path, data_dir: str | Path | None = None, allow_outside_root: bool = False
) -> tuple[np.ndarray, Pinhole]:
    """``([n, 4, 4] OpenGL world_from_cam, first camera)`` of the views a run was trained on
    (``allow_outside_root``: read a dataset whose frames name files outside it, whatever the run's
    setting)."""
    cfg, meta = rundir.read_config(Path(run_dir)), rundir.read_meta(Path(run_dir))
    data_cfg = _data_config(cfg.data, allow_outside_root)
    train = load_dataset(data_dir or meta["data_dir"], data_cfg, splits=("train",)).splits["train"]
    if not len(train):
        raise DatasetError(
            f"{data_dir or meta['data_dir']}: the dataset has no training views to derive a path "
            "from"
        )
    return train.poses, train.cams[0]


def open_path(
    run_dir: str | Path,
    kind: PathKind,
    n_frames: int,
    data_dir: str | Path | None = None,
    max_side: int | None = None,
    multiple: int = 1,
    allow_outside_root: bool = False,
) -> PathRender:
    """The run of ``run_dir`` set up to render the ``kind`` path (:mod:`nerf.export.camera_paths`)
    of its training cameras about its box centre: ``n_frames`` frames with the first training
    camera's intrinsics (:func:`path_camera` of ``max_side`` and ``multiple``)."""
    cfg, model, ckpt, meta, autocast, precision, _ = open_run(run_dir)
    train_poses, cam = training_poses(run_dir, data_dir, allow_outside_root)
    centre = model.box.centre.numpy()  # the box the run was trained in
    poses = path_poses(kind, train_poses, centre, n_frames)
    return PathRender(
        model,
        autocast,
        cfg.train.chunk_rays,
        poses,
        path_camera(cam, max_side, multiple),
        box_z_range(poses, model.box),
        ckpt["step"],
        precision,
    )


def render_run(
    run_dir: str | Path,
    out_dir: str | Path,
    split: str = "test",
    path: str | None = None,
    n_frames: int = 40,
    data_dir: str | Path | None = None,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    allow_outside_root: bool = False,
    scale: float = 1.0,
) -> dict:
    """Render ``split`` views (or ``path="spiral"``) of a trained run into ``out_dir`` atomically,
    holding its lock (see the module docstring). Each view's files are named by
    :func:`view_stems` (unique, inside ``out_dir``); ``allow_outside_root``: read a dataset whose
    frames name files outside it, whatever the run's setting; ``scale``: every camera at 1/scale
    of its resolution (:func:`scaled_camera`)."""
    out_dir = refuse_non_directory(out_dir)
    if not (math.isfinite(scale) and scale > 0):
        raise RunDirError(f"scale must be a positive number, got {scale}")
    with directory_lock(out_dir, "render output"):
        return _render_locked(
            run_dir,
            out_dir,
            split,
            path,
            n_frames,
            data_dir,
            limit,
            progress,
            allow_outside_root,
            scale,
        )


def scaled_camera(cam: Pinhole, scale: float) -> Pinhole:
    """``cam`` at 1/``scale`` of its resolution (sides rounded, at least 1 pixel): the same view
    with pixels ``scale`` times wider (the footprint the rays carry grows with them)."""
    if scale == 1.0:
        return cam
    w, h = (max(1, int(round(x / scale))) for x in (cam.w, cam.h))
    return cam.resized(w, h)


def _render_locked(
    run_dir: str | Path,
    out_dir: Path,
    split: str,
    path: str | None,
    n_frames: int,
    data_dir: str | Path | None,
    limit: int | None,
    progress: Callable[[int, int], None] | None,
    allow_outside_root: bool = False,
    scale: float = 1.0,
) -> dict:
    """:func:`render_run` once the lock of ``out_dir`` is held."""
    if path is not None and path not in PATH_KINDS:
        raise RunDirError(f"unknown camera path {path!r} (supported: {', '.join(PATH_KINDS)})")
    cfg, model, ckpt, meta, autocast, precision, _ = open_run(run_dir)
    data = load_dataset(
        data_dir or meta["data_dir"],
        _data_config(cfg.data, allow_outside_root),
        splits=("train", split) if path is None else ("train",),
    )
    if path is not None:
        train = data.splits["train"]
        poses = path_poses(path, train.poses, model.box.centre.numpy(), n_frames)  # about its box
        cams = [train.cams[0]] * len(poses)
        names = [f"{path}_{k:03d}" for k in range(len(poses))]
        sources = [None] * len(poses)
    else:
        views = data.splits[split]
        if not len(views):
            raise DatasetError(f"{data.root}: the dataset has no {split!r} views to render")
        poses, cams, sources = views.poses, views.cams, views.names
        names = view_stems(views.names, RENDER_SUFFIXES)
    if limit is not None:
        poses, cams, names, sources = poses[:limit], cams[:limit], names[:limit], sources[:limit]
    cams = [scaled_camera(c, scale) for c in cams]
    times = []
    with atomic_directory(out_dir) as tmp:
        for k, (pose, cam, name) in enumerate(zip(poses, cams, names)):
            rgb, acc, z, seconds = render_frame(model, pose, cam, cfg.train.chunk_rays, autocast)
            times.append(seconds)
            imageio.write_png(tmp / f"{name}.png", imageio.srgb_from_linear(rgb))
            imageio.write_png(tmp / f"{name}_opacity.png", np.clip(acc, 0, 1))
            np.save(tmp / f"{name}_depth.npy", z)
            imageio.write_exr(
                tmp / f"{name}.exr",
                {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "A": acc, "Z": z},
            )
            if progress:
                progress(k + 1, len(poses))
        info = {
            "run_dir": str(run_dir),
            "split": split if path is None else None,
            "path": path,
            "scale": scale,
            "frames": [
                {
                    "name": n,
                    **({"file_path": v} if v is not None else {}),
                    "transform_matrix": p.tolist(),
                    "fl_x": c.fl_x,
                    "fl_y": c.fl_y,
                    "cx": c.cx,
                    "cy": c.cy,
                    "w": c.w,
                    "h": c.h,
                }
                for n, v, p, c in zip(names, sources, poses, cams)
            ],
            "render_s_per_view": times,
            "render_s_median": float(np.median(times)) if times else None,
            "checkpoint_step": ckpt["step"],
            "precision": precision,
            "depth": (
                "z_depth along the optical axis, world units; "
                f"0 where opacity < {OPACITY_FOR_DEPTH}"
            ),
            "background": list(data.background),
        }
        write_json_atomic(tmp / "render.json", info)
    return info
