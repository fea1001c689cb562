"""COLMAP sparse models on disk: a pure reader of the text and binary formats.

No pycolmap: this module is for the stages that must not import it (nerf reads ``nerflab train
COLMAP_DIR`` through it; pycolmap stays in :mod:`pipeline.pose.colmap`). The formats are COLMAP's
documented ones (``src/colmap/scene/reconstruction_io.cc``)::

    cameras.txt    CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]
    images.txt     IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
                   (then one line of POINTS2D[] as X Y POINT3D_ID)
    points3D.txt   POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID POINT2D_IDX)

    cameras.bin    uint64 n; per camera: int32 id, int32 model_id, uint64 width, uint64 height,
                   float64 params[]
    images.bin     uint64 n; per image: int32 id, float64 q[4], float64 t[3], int32 camera_id,
                   NAME\\0, uint64 n_points2D, (float64 x, float64 y, int64 point3D_id)[n_points2D]
    points3D.bin   uint64 n; per point: uint64 id, float64 xyz[3], uint8 rgb[3], float64 error,
                   uint64 track_length, (int32 image_id, int32 point2D_idx)[track_length]

all little-endian. ``(q, t)`` is ``cam_from_world`` in OpenCV camera axes (+X right, +Y down, +Z
forward): ``p_cam = R(q) p_world + t``, ``q = (w, x, y, z)`` a unit quaternion.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.core.errors import NerflabError

# COLMAP's camera models: id -> (name, number of params)
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
MODEL_IDS = {name: (i, n) for i, (name, n) in CAMERA_MODELS.items()}


class ColmapFormatError(NerflabError, ValueError):
    """A COLMAP model file that cannot be read; the message names the file and the problem."""


class ColmapCamera(NamedTuple):
    id: int
    model: str  # COLMAP model name (PINHOLE, OPENCV, ...)
    width: int
    height: int
    params: tuple[float, ...]  # in COLMAP's order for the model


class ColmapImage(NamedTuple):
    id: int
    qvec: np.ndarray  # [4] (w, x, y, z) cam_from_world rotation
    tvec: np.ndarray  # [3] cam_from_world translation
    camera_id: int
    name: str  # path relative to the image folder COLMAP was given

    @property
    def world_from_cam(self) -> np.ndarray:
        """``[4, 4]`` OpenCV camera-to-world (the inverse of ``(R(q), t)``)."""
        r = rotation_from_qvec(self.qvec)
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self.tvec
        return m


class ColmapModel(NamedTuple):
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: np.ndarray  # [n, 3] float64 world xyz
    colours: np.ndarray  # [n, 3] uint8 rgb (sRGB as COLMAP samples the images)


class Tracks(NamedTuple):
    """The sparse points with their observations, flat: observation ``k`` is point
    ``obs_point[k]`` seen by image ``obs_image[k]`` (an image id of ``images``)."""

    points: np.ndarray  # [n, 3] float64 world xyz
    errors: np.ndarray  # [n] float64 mean reprojection error, pixels
    obs_point: np.ndarray  # [m] int64 index into points
    obs_image: np.ndarray  # [m] int64 image id


def rotation_from_qvec(q: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation of the quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def qvec_from_rotation(r: np.ndarray) -> np.ndarray:
    """``[4]`` unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (Shepperd's
    method)."""
    r = np.asarray(r, np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        )
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))  # 0 only off SO(3)
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def model_files(model_dir: Path) -> str | None:
    """``"bin"`` or ``"txt"``: the format of the model in ``model_dir`` (binary preferred), None
    without one."""
    for ext in ("bin", "txt"):
        if (model_dir / f"cameras.{ext}").is_file() and (model_dir / f"images.{ext}").is_file():
            return ext
    return None


def read_model(model_dir: str | Path, points: bool = True) -> ColmapModel:
    """The COLMAP model in ``model_dir`` (``cameras`` / ``images`` / ``points3D``, ``.bin`` or
    ``.txt``).

    ``points3D`` is optional (an empty cloud without it, or with ``points=False``).

    Raises:
        ColmapFormatError: no model there, or a file that does not parse (the file is named).
    """
    d = Path(model_dir)
    ext = model_files(d)
    if ext is None:
        raise ColmapFormatError(
            f"{d}: no COLMAP model (need cameras.bin + images.bin or cameras.txt + images.txt)"
        )
    reader = _BIN if ext == "bin" else _TXT
    cams = _guarded(d / f"cameras.{ext}", reader["cameras"])
    imgs = _guarded(d / f"images.{ext}", reader["images"])
    p = d / f"points3D.{ext}"
    pts, rgb = (
        _guarded(p, reader["points"])
        if points and p.is_file()
        else (np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    )
    missing = sorted({im.camera_id for im in imgs.values()} - set(cams))
    if missing:
        raise ColmapFormatError(
            f"{d / f'images.{ext}'}: images refer to cameras {missing[:3]} not in cameras.{ext}"
        )
    return ColmapModel(cams, imgs, pts, rgb)


def read_tracks(model_dir: str | Path) -> Tracks | None:
    """The points of the model in ``model_dir`` with their tracks (None without a points3D file).

    Raises:
        ColmapFormatError: a points file that does not parse (the file is named).
    """
    d = Path(model_dir)
    ext = model_files(d) or "bin"
    p = d / f"points3D.{ext}"
    if not p.is_file():
        return None
    return _guarded(p, _read_tracks_bin if ext == "bin" else _read_tracks_txt)


def _guarded(path: Path, fn):
    try:
        return fn(path)
    except (OSError, ValueError, IndexError, KeyError, struct.error, UnicodeDecodeError) as e:
        raise ColmapFormatError(f"{path}: not a COLMAP model file: {e}") from e


def _data_lines(path: Path) -> list[str]:
    return [
        ln.strip()
        for ln in path.read_text().splitlines()
        if ln.strip() and not ln.lstrip().startswith("#")
    ]


def _camera(cid: int, model: str, w: int, h: int, params) -> ColmapCamera:
    if model not in MODEL_IDS:
        raise ValueError(f"camera {cid}: unknown camera model {model!r}")
    if len(params) != MODEL_IDS[model][1]:
        raise ValueError(
            f"camera {cid}: {model} has {MODEL_IDS[model][1]} parameters, got {len(params)}"
        )
    return ColmapCamera(cid, model, int(w), int(h), tuple(float(x) for x in params))


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    out = {}
    for ln in _data_lines(path):
        f = ln.split()
        out[int(f[0])] = _camera(int(f[0]), f[1], int(f[2]), int(f[3]), f[4:])
    return out


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    # the POINTS2D line of an image may be empty, so lines are read in pairs, blank ones included
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    while lines and not lines[-1].strip():
        lines.pop()
    out = {}
    for k in range(0, len(lines), 2):
        f = lines[k].split(maxsplit=9)
        if not f:
            continue
        iid = int(f[0])
        out[iid] = ColmapImage(
            iid, np.array(f[1:5], np.float64), np.array(f[5:8], np.float64), int(f[8]), f[9]
        )
    return out


def _read_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = [ln.split() for ln in _data_lines(path)]
    xyz = np.array([r[1:4] for r in rows], np.float64).reshape(-1, 3)
    rgb = np.array([r[4:7] for r in rows], np.int64).reshape(-1, 3).astype(np.uint8)
    return xyz, rgb


class _Bytes:
    def __init__(self, path: Path):
        self.b, self.i = path.read_bytes(), 0

    def take(self, fmt: str):
        v = struct.unpack_from("<" + fmt, self.b, self.i)
        self.i += struct.calcsize("<" + fmt)
        return v

    def name(self) -> str:
        end = self.b.index(b"\x00", self.i)
        s = self.b[self.i : end].decode("utf-8")
        self.i = end + 1
        return s


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r, out = _Bytes(path), {}
    (n,) = r.take("Q")
    for _ in range(n):
        cid, mid, w, h = r.take("iiQQ")
        if mid not in CAMERA_MODELS:
            raise ValueError(f"camera {cid}: unknown camera model id {mid}")
        name, k = CAMERA_MODELS[mid]
        out[cid] = _camera(cid, name, w, h, r.take("d" * k))
    return out


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    r, out = _Bytes(path), {}
    (n,) = r.take("Q")
    for _ in range(n):
        iid, *qt, cid = r.take("i7di")
        name = r.name()
        (n2d,) = r.take("Q")
        r.i += n2d * struct.calcsize("<ddq")
        out[iid] = ColmapImage(iid, np.array(qt[:4]), np.array(qt[4:]), cid, name)
    return out


def _read_points_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    r = _Bytes(path)
    (n,) = r.take("Q")
    xyz, rgb = np.zeros((n, 3)), np.zeros((n, 3), np.uint8)
    for k in range(n):
        _, x, y, z, cr, cg, cb, _, track = r.take("Q3d3BdQ")
        xyz[k], rgb[k] = (x, y, z), (cr, cg, cb)
        r.i += track * struct.calcsize("<ii")
    return xyz, rgb


def _read_tracks_bin(path: Path) -> Tracks:
    r = _Bytes(path)
    (n,) = r.take("Q")
    xyz, err = np.zeros((n, 3)), np.zeros(n)
    obs_point, obs_image = [], []
    for k in range(n):
        _, x, y, z, _, _, _, e, track = r.take("Q3d3BdQ")
        xyz[k], err[k] = (x, y, z), e
        ids = np.frombuffer(r.b, "<i4", 2 * track, r.i)[0::2]
        r.i += track * struct.calcsize("<ii")
        obs_image.append(ids.astype(np.int64))
        obs_point.append(np.full(track, k, np.int64))
    return _tracks(xyz, err, obs_point, obs_image)


def _read_tracks_txt(path: Path) -> Tracks:
    rows = [ln.split() for ln in _data_lines(path)]
    xyz = np.array([r[1:4] for r in rows], np.float64).reshape(-1, 3)
    err = np.array([r[7] for r in rows], np.float64)
    obs_image = [np.array(r[8::2], np.int64) for r in rows]
    obs_point = [np.full(len(o), k, np.int64) for k, o in enumerate(obs_image)]
    return _tracks(xyz, err, obs_point, obs_image)


def _tracks(xyz, err, obs_point: list, obs_image: list) -> Tracks:
    empty = np.zeros(0, np.int64)
    return Tracks(
        xyz,
        err,
        np.concatenate(obs_point) if obs_point else empty,
        np.concatenate(obs_image) if obs_image else empty,
    )


_TXT = {"cameras": _read_cameras_txt, "images": _read_images_txt, "points": _read_points_txt}
_BIN = {"cameras": _read_cameras_bin, "images": _read_images_bin, "points": _read_points_bin}
