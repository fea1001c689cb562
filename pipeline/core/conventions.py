"""Camera conventions: the one place that knows how the axes of each tool are laid out.

Every pose is a 4x4 *camera-to-world* matrix ``world_from_cam`` whose columns are the camera's x, y
and z axes and its centre, in world coordinates. World frame: right-handed, **+Z up** (as Blender
and the NeRF-synthetic datasets). Tools disagree on which way the camera axes point:

================  ==========  ==========  ==============  =======================================
convention        camera +X   camera +Y   looks along     used by
================  ==========  ==========  ==============  =======================================
``mitsuba``       left        up          +Z              Mitsuba 3 ``look_at`` / sensor to_world
``opengl``        right       up          -Z              NeRF, Blender, nerfstudio transforms.json
``opencv``        right       down        +Z              OpenCV, COLMAP (world-to-camera stored)
================  ==========  ==========  ==============  =======================================

All are right-handed: a conversion right-multiplies by a sign matrix flipping two camera axes
(centre and world frame unchanged): ``world_from_cam_opengl = world_from_cam_mitsuba @ diag(-1, 1,
-1, 1)``, ``world_from_cam_opencv = world_from_cam_opengl @ diag(1, -1, -1, 1)``. Functions are
named ``<to>_from_<from>`` and act on ``[..., 4, 4]`` numpy arrays.

Pinhole (OpenCV pixel convention, as transforms.json): pixel ``(i, j)`` (column, row) covers
``[i, i+1) x [j, j+1)``, centre ``(i + 0.5, j + 0.5)``; with ``fl_x, fl_y, cx, cy`` in pixels, the
OpenGL-camera direction through ``(u, v)`` is ``d = ((u - cx) / fl_x, -(v - cy) / fl_y, -1)``.
Depth: ``z_depth`` is along the optical axis, ``ray_t`` along a *unit* ray from the camera centre:
``z_depth = ray_t / |d|``. Every camera read from a file is checked once, here
(:func:`intrinsics_from_json`, :func:`checked_world_from_cam`: :class:`CameraError`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Literal, NamedTuple

import numpy as np

from pipeline.core.distortion import (
    CameraError,
    Distortion,
    check_invertible,
    directions_opencv,
    distort,
    distortion_from_json,
)

# Sign matrices that flip camera axes (right-multiply a camera-to-world matrix).
_FLIP_XZ = np.diag([-1.0, 1.0, -1.0, 1.0])  # mitsuba <-> opengl
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])  # opengl <-> opencv


def _check_pose(world_from_cam: np.ndarray) -> np.ndarray:
    m = np.asarray(world_from_cam, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"expected camera-to-world matrices of shape [..., 4, 4], got {m.shape}")
    return m


def mitsuba_from_opengl(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenGL camera -> Mitsuba camera (the flip is its own inverse)."""
    return _check_pose(world_from_cam) @ _FLIP_XZ


def opencv_from_opengl(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenGL camera (+Y up, -Z forward) -> OpenCV/COLMAP camera (+Y down, +Z forward)."""
    return _check_pose(world_from_cam) @ _FLIP_YZ


def opengl_from_opencv(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenCV/COLMAP camera -> OpenGL camera."""
    return _check_pose(world_from_cam) @ _FLIP_YZ


def look_at_opengl(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world matrix (OpenGL axes) of a camera at ``eye`` looking at ``target``.

    The camera's +Y lies in the plane of ``up`` and the viewing direction. When ``up`` is
    (nearly) parallel to the viewing direction -- a camera straight above the target -- a
    perpendicular fallback up vector is used instead of producing a degenerate frame.

    Returns:
        ``[4, 4]`` float64 ``world_from_cam``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    forward = target - eye
    dist = np.linalg.norm(forward)
    if not np.isfinite(dist) or dist <= 0.0:
        raise ValueError(f"camera at {eye.tolist()} coincides with its look-at target")
    forward = forward / dist
    up = up / np.linalg.norm(up)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        # Looking along the up axis: pick the world axis least aligned with forward.
        alt = np.eye(3)[int(np.argmin(np.abs(forward)))]
        right = np.cross(forward, alt)
    right = right / np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    m = np.eye(4)
    m[:3, 0] = right
    m[:3, 1] = cam_up
    m[:3, 2] = -forward
    m[:3, 3] = eye
    return m


class Pinhole(NamedTuple):
    """Pinhole intrinsics in pixels (transforms.json names), with the lens's OpenCV distortion
    (:mod:`pipeline.core.distortion`; none by default). Every ray and projection function here
    applies it, so a camera with distortion is never silently treated as its ideal pinhole."""

    fl_x: float
    fl_y: float
    cx: float
    cy: float
    w: int
    h: int
    distortion: Distortion = Distortion()

    @property
    def undistorted(self) -> "Pinhole":
        """The ideal pinhole whose image plane the distortion warps (same focals and centre)."""
        return self._replace(distortion=Distortion())

    @staticmethod
    def from_fov_x(w: int, h: int, fov_x_deg: float) -> "Pinhole":
        """Square pixels, principal point at the centre, horizontal field of view in degrees."""
        fl = (w / 2.0) / math.tan(math.radians(fov_x_deg) / 2.0)
        return Pinhole(fl, fl, w / 2.0, h / 2.0, int(w), int(h))

    @property
    def camera_angle_x(self) -> float:
        """Horizontal field of view in radians (Blender/NeRF-synthetic name)."""
        return 2.0 * math.atan(self.w / (2.0 * self.fl_x))

    def matrix(self) -> np.ndarray:
        """``[3, 3]`` OpenCV intrinsic matrix K."""
        return np.array([[self.fl_x, 0, self.cx], [0, self.fl_y, self.cy], [0, 0, 1.0]])

    def resized(self, w: int, h: int) -> "Pinhole":
        """The same camera for the image resampled to ``w x h`` (the image plane is stretched)."""
        sx, sy = w / self.w, h / self.h
        return Pinhole(
            self.fl_x * sx,
            self.fl_y * sy,
            self.cx * sx,
            self.cy * sy,
            int(w),
            int(h),
            self.distortion,
        )

    def downscaled(self, k: int) -> "Pinhole":
        """The camera of a ``k x k`` box-filtered image cropped to a multiple of ``k`` (top-left
        kept)."""
        return Pinhole(
            self.fl_x / k,
            self.fl_y / k,
            self.cx / k,
            self.cy / k,
            self.w // k,
            self.h // k,
            self.distortion,
        )


_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")  # nerfstudio / COLMAP OPENCV names
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", *_DISTORTION_KEYS)


DOLLY_FROM, DOLLY_TO = 2.5, 0.8  # a dolly's first and last distance to its target, in radii
# a dataset's dolly with its truth (Blender-format frames; the split "dolly" of nerf's loader)
DOLLY_FILE = "transforms_dolly.json"


def dolly_line(
    target,
    direction,
    radius: float,
    n: int,
    start: float = DOLLY_FROM,
    end: float = DOLLY_TO,
    up=(0.0, 0.0, 1.0),
) -> np.ndarray:
    """``[n, 4, 4]`` OpenGL poses of one camera moving in a straight line towards ``target``
    along ``direction`` (target to camera, any length): frame ``t`` stands ``r_t * radius`` from
    the target, ``r_t`` evenly spaced from ``start`` to ``end``, looking at the target.

    Example: ``dolly_line((0, 0, 0), (1, 0, 0), 2.0, 3, 2.0, 1.0)[:, 0, 3]`` is ``[4, 3, 2]``.
    """
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    target = np.asarray(target, np.float64)
    factors = np.linspace(start, end, n) if n > 1 else np.array([start])
    return np.stack([look_at_opengl(target + f * radius * d, target, up) for f in factors])


def _image_size(values: Mapping[str, float], w: int, h: int, where: str) -> tuple[int, int]:
    """The size the intrinsics refer to: the JSON's ``w`` and ``h`` when it gives both, else the
    image's."""
    if not ("w" in values and "h" in values):
        return w, h
    sw, sh = values["w"], values["h"]
    if sw <= 0 or sh <= 0:
        raise CameraError(f"{where}: image size must be positive, got w = {sw:g}, h = {sh:g}")
    if not (float(sw).is_integer() and float(sh).is_integer()):
        raise CameraError(f"{where}: image size must be whole pixels, got w = {sw:g}, h = {sh:g}")
    return int(sw), int(sh)


def _check_principal_point(cx: float, cy: float, w: int, h: int, where: str) -> None:
    if not (0.0 <= cx <= w and 0.0 <= cy <= h):
        raise CameraError(
            f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the "
            f"{w} x {h} image [0, {w}] x [0, {h}]"
        )


def intrinsics_from_json(
    meta: Mapping, frame: Mapping | None, w: int, h: int, where: str
) -> Pinhole:
    """Pinhole intrinsics of an image of ``w x h`` pixels from transforms.json keys.

    Per-frame keys override the top-level ones (nerfstudio). ``fl_x`` (``fl_y`` defaults to it) or
    ``camera_angle_x`` (Blender) give the focal length; ``cx, cy`` default to the image centre; when
    the JSON gives both ``w`` and ``h`` and they differ from the image's size, the camera is
    :meth:`Pinhole.resized` (one of them alone says nothing about the other axis and is ignored).
    Distortion coefficients (``k1 k2 k3 k4 p1 p2``, nerfstudio's OPENCV keys) go into the camera's
    :class:`Distortion`, checked finite and one to one over the image (:func:`check_invertible`).

    Raises:
        CameraError: no focal length, or values no camera has (non-finite, focal <= 0, a field of
            view outside (0, pi), a principal point outside the image, a size that is not a positive
            whole number, a distortion that folds); the message starts with ``where``.
    """
    if w <= 0 or h <= 0:
        raise CameraError(f"{where}: the image is empty ({w} x {h} pixels)")
    src = {**meta, **{k: v for k, v in (frame or {}).items() if k in _INTRINSIC_KEYS}}
    try:
        values = {k: float(src[k]) for k in _INTRINSIC_KEYS if k in src}
    except (TypeError, ValueError):
        raise CameraError(
            f"{where}: intrinsics must be numbers, got "
            f"{ {k: src[k] for k in _INTRINSIC_KEYS if k in src} }"
        ) from None
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise CameraError(f"{where}: intrinsics {bad} are not finite")
    sw, sh = _image_size(values, w, h, where)
    if "fl_x" in values:
        fl_x = values["fl_x"]
        fl_y = values.get("fl_y", fl_x)
    elif "camera_angle_x" in values:
        angle = values["camera_angle_x"]
        if not 0.0 < angle < math.pi:
            raise CameraError(
                f"{where}: camera_angle_x = {angle} rad is not a field of view in (0, pi)"
            )
        fl_x = fl_y = 0.5 * sw / math.tan(0.5 * angle)
    else:
        raise CameraError(f"{where}: no intrinsics (need fl_x/fl_y or camera_angle_x)")
    if fl_x <= 0 or fl_y <= 0:
        raise CameraError(
            f"{where}: focal lengths must be positive, got fl_x = {fl_x}, fl_y = {fl_y}"
        )
    cx, cy = values.get("cx", sw / 2.0), values.get("cy", sh / 2.0)
    _check_principal_point(cx, cy, sw, sh, where)
    cam = Pinhole(fl_x, fl_y, cx, cy, sw, sh, distortion_from_json(meta, frame, where))
    check_invertible(cam, cam.distortion, where)
    return cam if (sw, sh) == (w, h) else cam.resized(w, h)


POSE_ROW_TOL = 1e-5  # largest |bottom row - [0, 0, 0, 1]| of an accepted camera-to-world matrix
ROTATION_TOL = (
    1e-3  # largest |R^T R - I| entry of an accepted rotation block (6-decimal JSON: ~1e-6)
)


def rotation_error(r: np.ndarray) -> float:
    """``max |R^T R - I|`` of a ``[3, 3]`` block: 0 for a rotation (or a reflection)."""
    r = np.asarray(r, np.float64)
    return float(np.abs(r.T @ r - np.eye(3)).max())


def _rotation_problem(r: np.ndarray) -> str | None:
    """What keeps the ``[3, 3]`` block ``r`` from being a rotation, or None when it is one."""
    err = rotation_error(r)
    if err > ROTATION_TOL:
        lengths = np.linalg.norm(r, axis=0)  # [3] column lengths: all equal for a uniform scale
        scaled = rotation_error(r / lengths.mean()) <= ROTATION_TOL
        why = (
            f"it carries a uniform scale of {lengths.mean():.6g}; "
            "the camera's scale belongs in the translation, not in the rotation"
            if scaled
            else f"column lengths {np.round(lengths, 4).tolist()}: scaled or sheared"
        )
        return f"rotation is not orthonormal (|R^T R - I| = {err:.3g}, {why})"
    det = float(np.linalg.det(r))
    if det <= 0:
        return (
            f"rotation is a reflection (det R = {det:.3g}); "
            "a camera-to-world rotation has det R = +1"
        )
    return None


def checked_world_from_cam(matrix, where: str) -> np.ndarray:
    """A camera-to-world matrix read from a file, checked to describe a rigid camera pose.

    Accepted: a finite ``4 x 4`` matrix with bottom row ``[0, 0, 0, 1]`` (to ``POSE_ROW_TOL``) and a
    rotation block ``R`` with ``max |R^T R - I| <= ROTATION_TOL`` and ``det R > 0``. A scaled or
    sheared block and a reflection are refused; a uniform scale is refused too, with the scale
    named, not divided out (docs/decisions.md#pipeline-camera-validation).

    Args:
        matrix: anything ``np.asarray`` turns into ``[4, 4]`` numbers (a transforms.json
            ``transform_matrix`` list of lists).
        where: the file and frame it came from (``"data/transforms.json: frame 3 (./train/r_3)"``).
    Returns:
        ``[4, 4]`` float64, unchanged (poses within the tolerances are not re-orthonormalised).
    Raises:
        CameraError: not a finite ``4 x 4`` matrix, a bottom row other than ``[0, 0, 0, 1]``, or a
            rotation block that is not a rotation (see above); the message starts with ``where``.
    """
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: transform_matrix must be a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise CameraError(f"{where}: transform_matrix must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        rows, cols = np.nonzero(~np.isfinite(m))
        raise CameraError(
            f"{where}: transform_matrix is not finite "
            f"(entries {list(zip(rows.tolist(), cols.tolist()))} are NaN or inf)"
        )
    row_err = float(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max())
    if row_err > POSE_ROW_TOL:
        raise CameraError(
            f"{where}: transform_matrix bottom row is {m[3].tolist()}, not [0, 0, 0, 1]"
        )
    problem = _rotation_problem(m[:3, :3])
    if problem is not None:
        raise CameraError(f"{where}: {problem}")
    return m


Split = Literal["train", "val", "test"]


HOLDOUT_MIN_VIEWS = 8  # fewer views than this are all kept for training (nothing is held out)


def holdout_split(i: int, n: int) -> Split:
    """The split of view ``i`` of ``n`` where a dataset names none (LLFF, nerfstudio hold-out rule).

    View ``i`` is a test view when ``i % 8 == 0``, a validation view when ``i % 8 == 1`` and a
    training view otherwise; with fewer than ``HOLDOUT_MIN_VIEWS`` (8) views every view trains.
    """
    if n < HOLDOUT_MIN_VIEWS:
        return "train"
    return "test" if i % 8 == 0 else ("val" if i % 8 == 1 else "train")


def capture_split(i: int, n: int) -> Split:
    """The split of photo ``i`` of ``n`` in a capture (a folder of photos): :func:`holdout_split`'s
    test views (every 8th) are held out and every other photo trains. A capture has no views to
    spare for validation; the training's monitor then renders a training view."""
    return "test" if holdout_split(i, n) == "test" else "train"


class Rays(NamedTuple):
    origins: np.ndarray  # [h, w, 3] world
    directions: np.ndarray  # [h, w, 3] world, unit length


def pixel_directions_opengl(cam: Pinhole) -> np.ndarray:
    """``[h, w, 3]`` OpenGL-camera directions through the pixel centres, z component -1 (not unit);
    with distortion, each pixel centre undistorted onto the ideal image plane."""
    if not cam.distortion.is_identity:
        v = directions_opencv(cam, cam.distortion)
        return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], -1)
    i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5, indexing="xy")
    return np.stack([(i - cam.cx) / cam.fl_x, -(j - cam.cy) / cam.fl_y, -np.ones_like(i)], -1)


def z_from_ray_t(ray_t: np.ndarray, cam: Pinhole) -> np.ndarray:
    """``[h, w]`` distances along the unit pixel rays -> z-depth along the optical axis."""
    return ray_t / np.linalg.norm(pixel_directions_opengl(cam), axis=-1)


def pixel_rays_opengl(world_from_cam: np.ndarray, cam: Pinhole) -> Rays:
    """World-space rays through every pixel centre of an OpenGL-convention camera.

    Returns unit directions; ``ray_t`` along them is a Euclidean distance from the camera centre.
    """
    m = _check_pose(world_from_cam)
    d_world = pixel_directions_opengl(cam) @ m[:3, :3].T
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    o = np.broadcast_to(m[:3, 3], d_world.shape).copy()
    return Rays(o, d_world)


def project_opengl(points_world: np.ndarray, world_from_cam: np.ndarray, cam: Pinhole):
    """Project world points into an OpenGL-convention camera.

    Args:
        points_world: ``[n, 3]``.
    Returns:
        ``(uv, z_depth)``: ``[n, 2]`` pixel coordinates (column, row; pixel centres at +0.5) and
        ``[n]`` z-depth along the optical axis (positive in front of the camera).
    """
    m = _check_pose(world_from_cam)
    cam_from_world = np.linalg.inv(m)
    p = (
        np.asarray(points_world, dtype=np.float64) @ cam_from_world[:3, :3].T
        + cam_from_world[:3, 3]
    )
    z = -p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.stack([p[:, 0] / z, -p[:, 1] / z], -1)  # OpenCV ideal image plane
        if not cam.distortion.is_identity:
            xy = distort(xy, cam.distortion)
        u = cam.fl_x * xy[:, 0] + cam.cx
        v = cam.fl_y * xy[:, 1] + cam.cy
    return np.stack([u, v], -1), z


def world_from_cam_opencv(cam_from_world_3x4: np.ndarray) -> np.ndarray:
    """Invert COLMAP's ``cam_from_world`` ``[3, 4]`` into a ``[4, 4]`` ``world_from_cam`` (OpenCV
    axes)."""
    r = np.asarray(cam_from_world_3x4, np.float64)[:3, :3]
    t = np.asarray(cam_from_world_3x4, np.float64)[:3, 3]
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ t
    return m


def focus_point(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """``[3]`` least-squares point nearest to all optical axes (the point the cameras look at).

    Args:
        world_from_cam_gl: ``[n, 4, 4]`` OpenGL camera-to-world matrices (cameras look along -Z).
    """
    m = _check_pose(world_from_cam_gl)
    d = -m[:, :3, 2] / np.linalg.norm(
        m[:, :3, 2], axis=-1, keepdims=True
    )  # [n, 3] viewing directions
    proj = (
        np.eye(3) - d[:, :, None] * d[:, None, :]
    )  # [n, 3, 3] projections orthogonal to each axis
    return np.linalg.lstsq(proj.sum(0), np.einsum("nij,nj->i", proj, m[:, :3, 3]), rcond=None)[0]
