"""Sparse depth from the SfM model beside a dataset: where each training view saw a COLMAP point.

A dataset posed by structure-from-motion (``nerflab pose``'s output, ns-process-data's, a COLMAP
folder) keeps its model (:data:`~nerf.data.layout_colmap.COLMAP_MODEL_DIRS`): points with tracks,
i.e. which images observed each point. An observation of point ``X`` by a training view with
centre ``o`` is a ray ``o + t (X - o) / |X - o|`` that must end at ``t = |X - o|``, whatever the
lens, the downscale or the EXIF turn of the copy the nerf stage reads: no pixel coordinate is used.

Frames: the model is in COLMAP's world, the dataset's cameras in the dataset's (world units of
``SceneData``); the similarity between them is fitted to the camera centres of the views both
hold (:func:`pipeline.core.sim3.umeyama`) and trusted only when every centre lands within
:data:`FRAME_TOLERANCE` of the cameras' spread and every optical axis within
:data:`AXIS_TOLERANCE_DEG`: a model of other cameras (an older reconstruction, another mapper)
gives no depth rather than wrong depth. The roll about the optical axis is not compared: the depth
rays use only the centres and the points, and a view the loader turned by a quarter to the split's
common size (:mod:`nerf.data.common_size`) rolls its camera with its pixels.

Uncertainty: a point triangulated with reprojection error ``e`` pixels by a camera of focal ``f``
at distance ``t`` is uncertain along the ray by about ``t e / f`` per unit of the baseline angle;
:func:`sparse_depth` records ``t * max(e, 0.5) / f * STD_PER_PIXEL`` and the model widens it to
its own sample spacing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import PurePosixPath

import numpy as np

from nerf.data.layout_colmap import colmap_dirs
from nerf.data.loader import SceneData
from pipeline.core.colmap_io import ColmapFormatError, read_model, read_tracks
from pipeline.core.conventions import opengl_from_opencv
from pipeline.core.sim3 import umeyama

FRAME_TOLERANCE = 1e-3  # centre residual / camera spread for the model's frame to be trusted
AXIS_TOLERANCE_DEG = 0.5  # largest optical-axis disagreement after the fit
MAX_ERROR_PX = 2.0  # observations of points with a larger mean reprojection error are left out
MIN_TRACK = 3  # points seen by fewer images are left out (two-view points are the least certain)
STD_PER_PIXEL = 20.0  # depth std per (t e / f): a wide baseline angle is ~1/20 rad and more


@dataclass(frozen=True)
class SparseDepth:
    """Observations of the SfM points by the training views, in the dataset's world frame."""

    view: np.ndarray  # [m] int64 training view index
    origins: np.ndarray  # [m, 3] float32 the view's camera centre
    dirs: np.ndarray  # [m, 3] float32 unit direction towards the point
    depth: np.ndarray  # [m] float32 distance to the point along dirs, world units
    std: np.ndarray  # [m] float32 its uncertainty, world units
    n_points: int  # distinct points observed
    source: str  # the model directory, relative to the dataset root

    def __len__(self) -> int:
        return len(self.depth)


def _key(name: str) -> str:
    """An image name compared without its extension (the pose stage writes PNG copies of JPGs)."""
    return PurePosixPath(name).with_suffix("").as_posix()


def _matched(model_names: dict[int, str], view_names: list[str]) -> dict[int, int]:
    """COLMAP image id -> training view index, by name without extension, the view's path taken
    whole or without its first folder (``images/a.png`` is COLMAP's ``a.jpg``)."""
    index = {}
    for i, n in enumerate(view_names):
        p = PurePosixPath(n)
        index.setdefault(_key(n), i)
        if len(p.parts) > 1:
            index.setdefault(_key(PurePosixPath(*p.parts[1:]).as_posix()), i)
    return {iid: index[_key(n)] for iid, n in model_names.items() if _key(n) in index}


def sparse_depth(data: SceneData) -> tuple[SparseDepth | None, str]:
    """The training views' observations of the SfM points beside ``data`` (module docstring), or
    None; with the reason either way."""
    found = colmap_dirs(data.root)
    if found is None:
        return None, "no SfM model beside the dataset"
    model_dir = found[0]
    where = model_dir.relative_to(data.root).as_posix()
    try:
        model = read_model(model_dir, points=False)
        tracks = read_tracks(model_dir)
    except ColmapFormatError as e:
        return None, f"the SfM model {where} does not read: {e}"
    if tracks is None or not len(tracks.points):
        return None, f"the SfM model {where} has no points"
    train = data.splits["train"]
    match = _matched({i: im.name for i, im in model.images.items()}, train.names)
    if len(match) < 3:
        return None, f"the SfM model {where} holds {len(match)} of the training views (need 3)"
    ids = sorted(match)
    colmap_pose = np.stack([opengl_from_opencv(model.images[i].world_from_cam) for i in ids])
    ours = train.poses[[match[i] for i in ids]]
    fit, why = model_frame(colmap_pose, ours)
    if fit is None:
        return None, f"the SfM model {where} is not the dataset's cameras: {why}"
    keep = (tracks.errors <= MAX_ERROR_PX) & (
        np.bincount(tracks.obs_point, minlength=len(tracks.points)) >= MIN_TRACK
    )
    obs = keep[tracks.obs_point] & np.isin(tracks.obs_image, ids)
    pts = fit.apply(tracks.points)  # [n, 3] dataset frame
    view = np.array([match[i] for i in tracks.obs_image[obs]], np.int64)
    point = tracks.obs_point[obs]
    o = train.poses[view, :3, 3]
    v = pts[point] - o
    t = np.linalg.norm(v, axis=1)
    forward = -train.poses[view, :3, 2]  # OpenGL: the camera looks down -Z
    front = (np.einsum("ij,ij->i", v, forward) > 1e-6 * t) & (t > 0)
    view, point, o, v, t = view[front], point[front], o[front], v[front], t[front]
    # the error's angle: pixels over the focal length of the images COLMAP measured them in
    focal = {i: model.cameras[im.camera_id].params[0] for i, im in model.images.items()}
    fl = np.array([focal[i] for i in tracks.obs_image[obs]])[front]
    err = np.maximum(tracks.errors[point], 0.5)
    sd = SparseDepth(
        view,
        o.astype(np.float32),
        (v / t[:, None]).astype(np.float32),
        t.astype(np.float32),
        (t * err / fl * STD_PER_PIXEL).astype(np.float32),
        int(len(np.unique(point))),
        where,
    )
    if not len(sd):
        return None, f"the SfM model {where}: no point seen by 3+ views within {MAX_ERROR_PX} px"
    return sd, (
        f"{len(sd)} observations of {sd.n_points} SfM points ({where}, seen by {MIN_TRACK}+ "
        f"views, error <= {MAX_ERROR_PX:g} px) by {len(np.unique(view))} training views"
    )


def model_frame(colmap_pose: np.ndarray, ours: np.ndarray):
    """The similarity from COLMAP's world to the dataset's, fitted to the camera centres of
    ``colmap_pose`` and ``ours`` (``[n, 4, 4]`` OpenGL camera-to-world, the same views), and
    ``""``; or None with the disagreement that refuses it (module docstring: the optical axes are
    compared, not the roll about them)."""
    try:
        fit = umeyama(colmap_pose[:, :3, 3], ours[:, :3, 3])
    except ValueError as e:
        return None, str(e)
    spread = float(np.linalg.norm(ours[:, :3, 3] - ours[:, :3, 3].mean(0), axis=1).max())
    res = np.linalg.norm(fit.apply(colmap_pose[:, :3, 3]) - ours[:, :3, 3], axis=1).max()
    if not spread > 0 or res > FRAME_TOLERANCE * spread:
        return None, f"camera centres {res:.3g} apart after the best fit (spread {spread:.3g})"
    forward = colmap_pose[:, :3, 2] @ fit.rotation.T  # [n, 3] +Z (OpenGL: the camera looks down -Z)
    theirs = ours[:, :3, 2]
    cos = np.einsum("ni,ni->n", forward, theirs) / (
        np.linalg.norm(forward, axis=1) * np.linalg.norm(theirs, axis=1)
    )
    cos = np.clip(cos, -1, 1)
    worst = float(np.degrees(np.arccos(cos)).max())
    if worst > AXIS_TOLERANCE_DEG:
        return None, f"optical axes {worst:.2g} deg apart after the best fit"
    return fit, ""
