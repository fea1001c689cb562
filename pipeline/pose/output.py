"""What the pose stage writes: the normalised frame, the scene box from the sparse points, the
dataset the nerf stage reads (images undistorted or the lens kept for the rays: ``undistort`` in
:class:`~pipeline.pose.config.PoseConfig`).

Beside our own keys, the dataset carries what other tools read as their own (each checked with that
tool's parser where it is installed: ``tests/pipeline/test_interop_nerfstudio.py``):

- nerfstudio: ``applied_transform`` / ``applied_scale`` in a frame whose centring nerfstudio repeats
  as the identity (:func:`normalisation`), so its ``transform_poses_to_original_space`` gives back
  COLMAP's frame exactly; ``ply_file_path`` -> ``sparse_pc.ply``, COLMAP's points (with colours)
  as ``applied_transform @ [p_colmap, 1]``, *before* ``applied_scale``: the frame ns-process-data
  writes them in, which nerfstudio's parser multiplies by ``applied_scale`` (a cloud already scaled
  would land ``applied_scale`` times too far out); with the file there, ``load_3D_points`` neither
  prompts on stdin nor rewrites transforms.json;
- nerfstudio's COLMAP parser: ``train_list.txt``, ``val_list.txt`` (and ``validation_list.txt``,
  the same names) and ``test_list.txt`` beside ``colmap/``: the image names of each split, as
  COLMAP's model names them (relative to ``images/``);
- instant-ngp: ``aabb_scale`` (the smallest power of two whose cube, at instant-ngp's default
  ``scale`` 0.33 and ``offset`` 0.5 written beside it, holds the aabb), ``is_fisheye`` and, when
  the rays keep the lens, ``k1 k2 k3 k4 p1 p2``.
"""

from __future__ import annotations

import itertools
import os
import shutil
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.core.colmap_io import model_files, read_model
from pipeline.core.conventions import Pinhole, focus_point, opengl_from_opencv
from pipeline.core.distortion import undistort_image
from pipeline.core.fsutil import write_json_atomic
from pipeline.core.imageio import write_png
from pipeline.core.interop import ngp_keys
from pipeline.core.sim3 import rotation_to_align
from pipeline.pose.colmap import Component
from pipeline.pose.config import HELP, PoseConfig, PoseError
from pipeline.pose.inputs import (
    Frame,
    PoseInput,
    checked_header,
    checked_image,
    mask_in_stored_order,
    upright_mask,
)
from pipeline.pose.working import COPY_PNG_LEVEL, needs_upright_copy, write_upright


def normalisation(world_from_cam_gl: np.ndarray) -> tuple[np.ndarray, float]:
    """``(applied_transform [3, 4], applied_scale)``: mean up -> +Z, the cameras' mean centre at the
    origin, the farthest camera at distance 1.

    The origin is the mean camera centre, not the point the cameras look at, because that is the
    centre nerfstudio's parser takes (``center_method="poses"``) and it applies ``applied_scale``
    *after* its own centring: with the centres' mean already at 0 (and the mean up already on +Z)
    its centring is the identity and ``transform_poses_to_original_space`` returns COLMAP's frame
    exactly; with any other origin it is off by ``|mean centre| * |1 / applied_scale - 1|``.
    """
    up = world_from_cam_gl[:, :3, 1].mean(0)
    r = rotation_to_align(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
    c = world_from_cam_gl[:, :3, 3].mean(0)
    transform = np.concatenate([r, (-r @ c)[:, None]], 1)
    centres = world_from_cam_gl[:, :3, 3] @ r.T + transform[:, 3]
    scale = 1.0 / max(float(np.linalg.norm(centres, axis=1).max()), 1e-12)
    return transform, scale


def apply_normalisation(
    world_from_cam_gl: np.ndarray, transform: np.ndarray, scale: float
) -> np.ndarray:
    m = np.array(world_from_cam_gl, copy=True)
    m[:, :3, :3] = transform[:, :3] @ m[:, :3, :3]
    m[:, :3, 3] = scale * (m[:, :3, 3] @ transform[:, :3].T + transform[:, 3])
    return m


def points_near_cameras(points: np.ndarray, poses: np.ndarray, min_points: int = 10) -> np.ndarray:
    """``[m, 3]`` the sparse points no farther from the cameras' focus point (the point nearest all
    optical axes) than the cameras' median distance to it: the region the cameras surround. An
    object in empty space keeps all its points; a capture of an object on a ground under a sky drops
    the ground and the sky far away (SIFT finds them too), which would otherwise stretch the box to
    hundreds of times the cameras' spread. All points when fewer than ``min_points`` are that
    near."""
    focus = focus_point(poses)
    radius = float(np.median(np.linalg.norm(poses[:, :3, 3] - focus, axis=1)))
    near = np.linalg.norm(points - focus, axis=1) <= radius
    return points[near] if near.sum() >= min_points else points


def robust_aabb(
    points: np.ndarray, percentile: float, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    lo = np.percentile(points, percentile, axis=0)
    hi = np.percentile(points, 100 - percentile, axis=0)
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


class Normalised(NamedTuple):
    """The main component in the output frame (see the module docstring)."""

    poses: (
        np.ndarray
    )  # [n_registered, 4, 4] OpenGL world_from_cam of the registered views, input order
    transform: np.ndarray  # [3, 4] applied_transform
    scale: float  # applied_scale
    aabb_lo: np.ndarray  # [3] lower corner of the robust box around the sparse points
    aabb_hi: np.ndarray  # [3] upper corner


def normalise(
    main: Component, registered: list[Frame], cfg: PoseConfig, data_dir: Path
) -> Normalised:
    """Poses and the sparse points' box in the output frame (mean up on +Z, unit camera radius)."""
    gl = np.stack([opengl_from_opencv(main.poses[fr.name]) for fr in registered])
    transform, scale = normalisation(gl)
    poses_out = apply_normalisation(gl, transform, scale)
    pts = main.points[(main.track_lengths >= 2)] if len(main.points) else main.points
    pts_out = scale * (pts @ transform[:, :3].T + transform[:, 3])
    if len(pts_out) < 10:
        raise PoseError(
            f"{data_dir}: only {len(pts_out)} sparse points; cannot bound the scene; {HELP}"
        )
    lo, hi = robust_aabb(
        points_near_cameras(pts_out, poses_out), cfg.aabb_percentile, cfg.aabb_margin
    )
    return Normalised(poses_out, transform, scale, lo, hi)


def split_lists(out_frames: list[dict]) -> dict[str, list[str]]:
    """``{"train": [file_path, ...], "val": [...], "test": [...]}`` of the output frames."""
    return {
        s: [f["file_path"] for f in out_frames if f["split"] == s] for s in ("train", "val", "test")
    }


def _undistorted_copy(src: Path, dst: Path, cam: Pinhole) -> None:
    """``src`` resampled into ``cam``'s undistorted pinhole, written to ``dst`` (PNG)."""
    _write_png(checked_image(src), dst, cam)


def _write_png(img: np.ndarray, dst: Path, cam: Pinhole | None) -> None:
    """``img`` ``[h, w, c]`` (resampled into ``cam``'s undistorted pinhole when given) as the PNG
    ``dst``; a grey picture stays grey."""
    out = undistort_image(img, cam, cam.distortion) if cam is not None else img
    if (
        img.ndim == 3
        and img.shape[2] == 3
        and np.array_equal(img[..., 0], img[..., 1])
        and np.array_equal(img[..., 0], img[..., 2])
    ):
        out = out[..., 0]  # a grey mask stays grey
    write_png(dst, np.clip(out, 0.0, 1.0), compress_level=COPY_PNG_LEVEL)


# what the pose stage itself writes at the top of its output: no copied view may take these names
RESERVED_NAMES = frozenset(
    {"colmap", "transforms.json", "meta.json", "pose_report.json", "sparse_pc.ply"}
    | {"train_list.txt", "val_list.txt", "validation_list.txt", "test_list.txt"}
)


def free_name(wanted: str, taken: set[str]) -> str:
    """``wanted`` (a relative path in the output), or where another view or a file of the pose
    stage has it already, the first free of ``STEM-2.SUFFIX``, ``STEM-3.SUFFIX``, ...; under
    ``images/`` where its first folder is one of the stage's own (:data:`RESERVED_NAMES`); a path
    that would leave the output (absolute, ``..``) becomes ``images/NAME``.

    >>> free_name("images/r.png", {"images/r.png"}), free_name("colmap/r.png", set())
    ('images/r-2.png', 'images/colmap/r.png')
    >>> free_name("../r.png", set()), free_name("/abs/r.png", set())
    ('images/r.png', 'images/r.png')
    """
    wanted = os.path.normpath(wanted)
    if os.path.isabs(wanted) or wanted.split("/")[0] in ("..", "."):
        wanted = f"images/{Path(wanted).name}"
    if wanted.split("/")[0] in RESERVED_NAMES:
        wanted = f"images/{wanted}"
    p = Path(wanted)
    numbered = (str(p.with_name(f"{p.stem}-{k}{p.suffix}")) for k in itertools.count(2))
    candidates = itertools.chain([wanted], numbered)
    return next(c for c in candidates if c not in taken)


def output_names(registered: list[Frame], cams: dict[str, Pinhole | None]) -> list[str]:
    """The relative path of each registered view's image in the output, unique (see
    :func:`free_name`): its input path (inside the input, :func:`~pipeline.pose.inputs.discover`),
    as a PNG where its image is resampled. Views keeping their input name are placed first, so an
    undistorted ``r.jpg`` yields ``r.png`` to an ``r.png`` beside it (``r.jpg`` -> ``r.jpg.png``).
    """
    wanted = [
        fr.image_rel if cams.get(fr.name) is None else _as_png(fr.image_rel) for fr in registered
    ]
    order = sorted(range(len(wanted)), key=lambda i: wanted[i] != registered[i].image_rel)
    taken: set[str] = set()
    out = [""] * len(wanted)
    for i in order:
        name = wanted[i] if wanted[i] not in taken else registered[i].image_rel + ".png"
        out[i] = free_name(name, taken)
        taken.add(out[i])
    return out


def _as_png(rel: str) -> str:
    return str(Path(rel).with_suffix(".png"))


def copy_views(
    tmp: Path,
    registered: list[Frame],
    poses: np.ndarray,
    cams: dict[str, Pinhole | None] | None = None,
    untrusted: set[str] = frozenset(),
    upright: dict[str, Path] | None = None,
) -> list[dict]:
    """Copy the registered images (and masks) into ``tmp``; their transforms.json frames. A view
    whose ``cams`` entry is a camera (one with distortion, ``undistort="images"``) has its image
    and mask undistorted into PNG; a rotated image is written upright (from its ``upright`` copy
    when COLMAP read the same file). Every file lands inside ``tmp`` under a name of its own
    (:func:`output_names`; masks in ``masks/``, :func:`free_name`)."""
    out_frames = []
    cams, upright = cams or {}, upright or {}
    rels = output_names(registered, cams)
    taken = set(rels)
    for fr, pose, rel in zip(registered, poses, rels):
        cam = cams.get(fr.name)
        dst = tmp / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if cam is not None:
            _undistorted_copy(fr.src_image, dst, cam)  # read upright
        elif fr.name in upright and fr.sfm_path == fr.src_image:
            shutil.copy2(upright[fr.name], dst)  # the copy COLMAP read
        elif needs_upright_copy(checked_header(fr.src_image)):
            write_upright(fr.src_image, dst)
        else:
            shutil.copy2(fr.src_image, dst)
        entry = {
            "file_path": rel,
            "transform_matrix": pose.tolist(),
            "colmap_name": fr.name,
            "split": fr.split,
        }
        if fr.name in untrusted:
            entry["pose_trusted"] = False
        if fr.mask_src is not None and fr.mask_src.is_file():
            # upright as its image, resampled with it
            head = checked_header(fr.src_image)
            as_is = cam is None and not mask_in_stored_order(fr.mask_src, head)
            name = fr.mask_src.name if as_is else _as_png(fr.mask_src.name)
            mrel = free_name(f"masks/{name}", taken)
            taken.add(mrel)
            (tmp / "masks").mkdir(exist_ok=True)
            if as_is:
                shutil.copy2(fr.mask_src, tmp / mrel)
            else:
                _write_png(upright_mask(fr.mask_src, head), tmp / mrel, cam)
            entry["mask_path"] = mrel
        out_frames.append(entry)
    return out_frames


SPLIT_LISTS = {
    "train": ("train_list.txt",),
    "val": ("val_list.txt", "validation_list.txt"),
    "test": ("test_list.txt",),
}


def write_split_lists(tmp: Path, out_frames: list[dict]) -> None:
    """nerfstudio's COLMAP split files: each split's COLMAP image names, one per line."""
    for split, files in SPLIT_LISTS.items():
        names = "".join(f"{f['colmap_name']}\n" for f in out_frames if f["split"] == split)
        for name in files:
            (tmp / name).write_text(names)


PLY_NAME = "sparse_pc.ply"  # nerfstudio's name for it


def write_point_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY of ``xyz [n, 3]`` (float32) with ``rgb [n, 3]`` uint8 colours."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.zeros(len(xyz), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    rec["p"], rec["c"] = xyz, rgb
    path.write_bytes(header.encode() + rec.tobytes())


def write_nerfstudio_points(tmp: Path, transform: np.ndarray) -> str | None:
    """``sparse_pc.ply`` from the main COLMAP model (``colmap/sparse/0``) in nerfstudio's frame for
    it (module docstring); its name, or None when there is no model to take it from."""
    model_dir = tmp / "colmap" / "sparse" / "0"
    if model_files(model_dir) is None:
        return None
    model = read_model(model_dir)
    xyz = model.points @ transform[:, :3].T + transform[:, 3]
    write_point_ply(tmp / PLY_NAME, xyz, model.colours)
    return PLY_NAME


def camera_keys(cam: Pinhole, undistort: str = "images") -> dict:
    """A camera as transforms.json keys (shared at the top, or per frame): the pinhole and, with
    a lens, its distortion to apply (``undistort="rays"``) or the one undone
    (``undistorted_from``)."""
    lens = {}
    if not cam.distortion.is_identity:
        lens = (
            {"camera_model": "OPENCV", **cam.distortion.as_json()}
            if undistort == "rays"
            else {"undistorted_from": {"camera_model": "OPENCV", **cam.distortion.as_json()}}
        )
    return {
        "camera_model": "PINHOLE",
        "fl_x": cam.fl_x,
        "fl_y": cam.fl_y,
        "cx": cam.cx,
        "cy": cam.cy,
        "w": cam.w,
        "h": cam.h,
        **lens,
    }


def output_transforms(
    inp: PoseInput,
    cam: Pinhole,
    norm: Normalised,
    out_frames: list[dict],
    undistort: str = "images",
) -> dict:
    """The output transforms.json (the layout is documented in the module docstring)."""
    png = inp.frames[0].src_image.suffix == ".png"
    keys = camera_keys(cam, undistort)
    return {
        "camera_model": keys.pop("camera_model"),
        **{k: keys.pop(k) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")},
        "camera_angle_x": cam.camera_angle_x,
        **keys,
        "aabb": [norm.aabb_lo.tolist(), norm.aabb_hi.tolist()],
        # a box around sparse points: the nerf stage prefers silhouettes
        "aabb_source": "sfm_points",
        "applied_transform": norm.transform.tolist(),
        "applied_scale": norm.scale,
        **ngp_keys(norm.aabb_lo, norm.aabb_hi),
        "background": (inp.transforms or {}).get("background", "transparent" if png else "visible"),
        "frames": out_frames,
        **{f"{s}_filenames": v for s, v in split_lists(out_frames).items()},
    }


def write_dataset(
    tmp: Path,
    inp: PoseInput,
    registered: list[Frame],
    norm: Normalised,
    cam: Pinhole,
    undistort: str = "images",
    untrusted: set[str] = frozenset(),
    frame_cams: dict[str, Pinhole] | None = None,
    upright: dict[str, Path] | None = None,
) -> None:
    """The dataset the nerf stage reads: the registered images (and masks) and transforms.json.
    Views in ``frame_cams`` have a camera of their own (per-frame keys in transforms.json); views
    in ``upright`` are copied from their upright copy."""
    frame_cams = frame_cams or {}
    cam_of = {fr.name: frame_cams.get(fr.name, cam) for fr in registered}
    resample = {
        n: c for n, c in cam_of.items() if undistort == "images" and not c.distortion.is_identity
    }
    out_frames = copy_views(tmp, registered, norm.poses, resample, untrusted, upright)
    for fr, entry in zip(registered, out_frames):
        if fr.name in frame_cams:
            own = frame_cams[fr.name]
            entry.update(camera_keys(own, undistort))
    if not split_lists(out_frames)["train"]:
        raise PoseError(f"{inp.data_dir}: no training view registered; {HELP}")
    transforms = output_transforms(inp, cam, norm, out_frames, undistort)
    ply = write_nerfstudio_points(tmp, norm.transform)
    if ply is not None:
        transforms["ply_file_path"] = ply
    write_split_lists(tmp, out_frames)
    write_json_atomic(tmp / "transforms.json", transforms)
