"""Lens distortion: the OpenCV radial-tangential model, shared by synth, pose and nerf.

A camera with distortion maps a point ``(x, y)`` on the *ideal* normalised image plane (``x = X/Z``,
``y = Y/Z`` in OpenCV camera axes: +X right, +Y down, +Z forward) to the distorted point::

    r2 = x^2 + y^2
    radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3 + k4 r2^4
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

and the pixel is ``(fl_x x_d + cx, fl_y y_d + cy)``. These are COLMAP's ``OPENCV`` (k1, k2, p1,
p2), ``SIMPLE_RADIAL`` (k1) and ``RADIAL`` (k1, k2) models and nerfstudio's transforms.json keys
``k1 k2 k3 k4 p1 p2`` (k4 is the r^8 radial term, as nerfstudio applies it). The OpenCV fisheye
(equidistant) model is :class:`FisheyeDistortion`.

The *undistorted pinhole* of a distorted camera is the same ``fl_x, fl_y, cx, cy`` with no
distortion: the ideal camera whose image plane the distortion warps. :func:`undistort` inverts the
map; :func:`check_invertible` refuses a model that is not one to one over the image.

Cameras are duck-typed (``fl_x, fl_y, cx, cy, w, h``: a
:class:`~pipeline.core.conventions.Pinhole`); this module sits below
:mod:`pipeline.core.conventions`, which carries a :class:`Distortion` in every camera. Shapes:
points ``[..., 2]``; images ``[h, w, c]``; pixel coordinates are (column, row) with pixel centres at
``+0.5`` (the convention of :mod:`pipeline.core.conventions`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from pipeline.core.errors import NerflabError

DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
NEWTON_STEPS = 30
NEWTON_TOL = (
    1e-10  # |residual| on the normalised plane at which Newton stops (~1e-7 px at f = 1000)
)
ROUND_TRIP_TOL_PX = 1e-3  # largest accepted |distort(undistort(p)) - p| over the image, in pixels
SUPPORTED_MODELS = (
    "PINHOLE",
    "SIMPLE_PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "FULL_OPENCV",
    "OPENCV_FISHEYE",
)
FISHEYE_KEYS = ("k1", "k2", "k3", "k4")
FISHEYE_SMALL_R = 1e-4  # below this |xy| the fisheye map uses its series (theta_d / r -> 1)


class CameraError(NerflabError, ValueError):
    """Camera parameters no camera can have; the message names the file, frame and problem."""


class Distortion(NamedTuple):
    """OpenCV radial-tangential coefficients (all 0: a pinhole)."""

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    @property
    def is_identity(self) -> bool:
        return all(v == 0.0 for v in self)

    def as_json(self) -> dict[str, float]:
        """The transforms.json keys (all six, so that a reader never guesses a missing one)."""
        return {k: float(v) for k, v in zip(DISTORTION_KEYS, self)}

    @staticmethod
    def from_colmap(model: str, params) -> "Distortion":
        """The coefficients of a COLMAP camera (``model`` name, its ``params`` list)."""
        p = [float(x) for x in params]
        if model in ("PINHOLE", "SIMPLE_PINHOLE"):
            return Distortion()
        if model == "SIMPLE_RADIAL":  # f, cx, cy, k
            return Distortion(k1=p[3])
        if model == "RADIAL":  # f, cx, cy, k1, k2
            return Distortion(k1=p[3], k2=p[4])
        if model == "OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2
            return Distortion(k1=p[4], k2=p[5], p1=p[6], p2=p[7])
        if model == "OPENCV_FISHEYE":  # fx, fy, cx, cy, k1, k2, k3, k4
            return FisheyeDistortion(*p[4:8])
        raise CameraError(
            f"COLMAP camera model {model!r} is not supported (supported: "
            f"{', '.join(SUPPORTED_MODELS[:-1])})"
        )


class FisheyeDistortion(NamedTuple):
    """The OpenCV fisheye (equidistant) model's coefficients.

    COLMAP's and nerfstudio's ``OPENCV_FISHEYE``, instant-ngp's ``is_fisheye``: the ideal point
    ``(x, y)`` maps through its angle off the axis::

        r = sqrt(x^2 + y^2),  theta = atan(r)
        theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
        (x_d, y_d) = (theta_d / r) (x, y)

    With all k = 0 it is the equidistant projection, not a pinhole. Its inverse solves for ``theta``
    by Newton's method in one dimension; fields of view of 180 degrees or more have no ideal-plane
    point (``theta >= pi / 2``) and are refused by :func:`check_invertible`.
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    fisheye = True  # a class attribute, not a field: the projection differs from the pinhole's
    is_identity = False  # equidistant even with every k = 0

    def as_json(self) -> dict:
        """The transforms.json keys (camera_model included: p1, p2 do not exist in this model)."""
        return {
            "camera_model": "OPENCV_FISHEYE",
            **{k: float(v) for k, v in zip(FISHEYE_KEYS, self)},
        }


def distortion_from_json(
    meta: Mapping, frame: Mapping | None, where: str
) -> Distortion | FisheyeDistortion:
    """The distortion of a transforms.json camera (per-frame keys override top-level ones).

    Raises:
        CameraError: a coefficient that is not a finite number, or a ``camera_model`` whose
            projection is not the pinhole + radial-tangential one (fisheye, equirectangular).
    """
    src = {
        **meta,
        **{
            k: v
            for k, v in (frame or {}).items()
            if k in (*DISTORTION_KEYS, "camera_model", "is_fisheye")
        },
    }
    model = str(src.get("camera_model", "OPENCV")).upper()
    fisheye = model == "OPENCV_FISHEYE" or src.get("is_fisheye") is True
    if "FISHEYE" in model and not fisheye:
        raise CameraError(
            f"{where}: camera_model {src.get('camera_model')!r} is not supported; of the fisheye "
            "models pipeline/core/distortion.py implements OPENCV_FISHEYE (equidistant, k1..k4) "
            "only"
        )
    if model not in SUPPORTED_MODELS:
        raise CameraError(
            f"{where}: camera_model {src.get('camera_model')!r} is not supported; nerflab reads "
            "pinhole cameras with OpenCV radial-tangential distortion "
            f"({', '.join(SUPPORTED_MODELS)})"
        )
    values = {}
    for k in DISTORTION_KEYS:
        if k not in src or src[k] is None:
            continue
        try:
            v = float(src[k])
        except (TypeError, ValueError):
            raise CameraError(
                f"{where}: distortion coefficient {k} must be a number, got {src[k]!r}"
            ) from None
        if not math.isfinite(v):
            raise CameraError(f"{where}: distortion coefficient {k} = {v} is not finite")
        values[k] = v
    if fisheye:
        tangential = {k: values[k] for k in ("p1", "p2") if values.get(k)}
        if tangential:
            raise CameraError(
                f"{where}: a fisheye camera (OPENCV_FISHEYE / is_fisheye) with tangential terms "
                f"{tangential}: the OpenCV fisheye model has k1..k4 only"
            )
        return FisheyeDistortion(**{k: v for k, v in values.items() if k in FISHEYE_KEYS})
    return Distortion(**values)


def _fisheye_theta_d(theta: np.ndarray, d: FisheyeDistortion) -> tuple[np.ndarray, np.ndarray]:
    """``(theta_d, d theta_d / d theta)``."""
    t2 = theta * theta
    poly = 1.0 + t2 * (d.k1 + t2 * (d.k2 + t2 * (d.k3 + t2 * d.k4)))
    dpoly = 1.0 + t2 * (3.0 * d.k1 + t2 * (5.0 * d.k2 + t2 * (7.0 * d.k3 + t2 * 9.0 * d.k4)))
    return theta * poly, dpoly


def _fisheye_scale(r: np.ndarray, d: FisheyeDistortion) -> tuple[np.ndarray, np.ndarray]:
    """``(s, s' / r)`` of ``s(r) = theta_d(atan r) / r``, the factor on ``(x, y)``; the series
    ``s = 1 + (k1 - 1/3) r^2``, ``s' / r = 2 (k1 - 1/3)`` below :data:`FISHEYE_SMALL_R`."""
    small = r < FISHEYE_SMALL_R
    rs = np.where(small, 1.0, r)
    theta = np.arctan(rs)
    td, dtd = _fisheye_theta_d(theta, d)
    s = td / rs
    ds_over_r = (dtd * rs / (1.0 + rs * rs) - td) / rs**3
    return (
        np.where(small, 1.0 + (d.k1 - 1.0 / 3.0) * r * r, s),
        np.where(small, 2.0 * (d.k1 - 1.0 / 3.0), ds_over_r),
    )


def _undistort_fisheye(target: np.ndarray, d: FisheyeDistortion) -> tuple[np.ndarray, np.ndarray]:
    """Invert the fisheye map: Newton on ``theta_d(theta) = |xy_d|`` from ``theta = |xy_d|``, then
    ``r = tan(theta)``; not converged where no ``theta < pi / 2`` solves it."""
    rd = np.linalg.norm(target, axis=-1)
    theta = rd.copy()
    for _ in range(NEWTON_STEPS):
        td, dtd = _fisheye_theta_d(theta, d)
        res = td - rd
        if np.all(np.abs(res) < NEWTON_TOL):
            break
        theta = theta - res / np.where(np.abs(dtd) > 1e-12, dtd, 1e-12)
        theta = np.where(np.isfinite(theta), theta, rd)
    td, _ = _fisheye_theta_d(theta, d)
    converged = (np.abs(td - rd) < 1e3 * NEWTON_TOL) & (theta >= 0) & (theta < 0.5 * np.pi - 1e-6)
    r = np.tan(np.clip(theta, 0.0, 0.5 * np.pi - 1e-6))
    scale = np.where(
        rd < FISHEYE_SMALL_R, 1.0 / _fisheye_scale(rd, d)[0], r / np.where(rd > 0, rd, 1.0)
    )
    return target * scale[..., None], converged


def _radial(r2: np.ndarray, d: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """``(radial factor, its derivative by r2)``."""
    radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * (d.k3 + r2 * d.k4)))
    d_radial = d.k1 + r2 * (2.0 * d.k2 + r2 * (3.0 * d.k3 + r2 * 4.0 * d.k4))
    return radial, d_radial


def distort(xy: np.ndarray, d: Distortion) -> np.ndarray:
    """``[..., 2]`` ideal normalised points -> distorted normalised points."""
    xy = np.asarray(xy, np.float64)
    if getattr(d, "fisheye", False):
        return xy * _fisheye_scale(np.linalg.norm(xy, axis=-1), d)[0][..., None]
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial, _ = _radial(r2, d)
    xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y
    return np.stack([xd, yd], -1)


def distortion_jacobian(xy: np.ndarray, d: Distortion) -> np.ndarray:
    """``[..., 2, 2]`` Jacobian of :func:`distort` at ideal normalised points ``[..., 2]``."""
    xy = np.asarray(xy, np.float64)
    x, y = xy[..., 0], xy[..., 1]
    if getattr(d, "fisheye", False):  # d(s x)/dx = s + (s'/r) x^2, d(s x)/dy = (s'/r) x y
        s, g = _fisheye_scale(np.sqrt(x * x + y * y), d)
        a, b, c = s + g * x * x, g * x * y, s + g * y * y
        return np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)
    r2 = x * x + y * y
    radial, dr = _radial(r2, d)
    a = radial + 2.0 * x * x * dr + 2.0 * d.p1 * y + 6.0 * d.p2 * x  # dx_d/dx
    b = 2.0 * x * y * dr + 2.0 * d.p1 * x + 2.0 * d.p2 * y  # dx_d/dy = dy_d/dx
    c = radial + 2.0 * y * y * dr + 6.0 * d.p1 * y + 2.0 * d.p2 * x  # dy_d/dy
    return np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)


def undistort(xy_d: np.ndarray, d: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort` by Newton's method on the 2x2 Jacobian.

    A model that folds over (the map stops being one to one inside the image, as a strong barrel
    term does at large radii) does not converge there; :func:`check_invertible` refuses it rather
    than letting it be inverted into garbage.

    Returns:
        ``(xy, converged)``: ``[..., 2]`` ideal normalised points and ``[...]`` bool, False where
        the iteration did not reach :data:`NEWTON_TOL` (outside the model's one-to-one range).
    """
    target = np.asarray(xy_d, np.float64)
    if d.is_identity:
        return target.copy(), np.ones(target.shape[:-1], bool)
    if getattr(d, "fisheye", False):
        return _undistort_fisheye(target, d)
    xy = target.copy()
    for _ in range(NEWTON_STEPS):
        res = distort(xy, d) - target  # [..., 2]
        if np.all(np.abs(res) < NEWTON_TOL):
            break
        j = distortion_jacobian(xy, d)
        det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
        safe = np.where(np.abs(det) > 1e-12, det, 1e-12)
        dx = (j[..., 1, 1] * res[..., 0] - j[..., 0, 1] * res[..., 1]) / safe
        dy = (-j[..., 1, 0] * res[..., 0] + j[..., 0, 0] * res[..., 1]) / safe
        xy = xy - np.stack([dx, dy], -1)
        xy = np.where(np.isfinite(xy), xy, target)
    res = distort(xy, d) - target
    converged = np.all(np.abs(res) < 1e3 * NEWTON_TOL, axis=-1)
    return xy, converged


def normalised_from_pixels(uv: np.ndarray, cam) -> np.ndarray:
    """``[..., 2]`` pixel coordinates -> normalised (OpenCV) image-plane points."""
    uv = np.asarray(uv, np.float64)
    return np.stack([(uv[..., 0] - cam.cx) / cam.fl_x, (uv[..., 1] - cam.cy) / cam.fl_y], -1)


def pixels_from_normalised(xy: np.ndarray, cam) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    return np.stack([xy[..., 0] * cam.fl_x + cam.cx, xy[..., 1] * cam.fl_y + cam.cy], -1)


def pixel_centres(cam) -> np.ndarray:
    """``[h, w, 2]`` the (column, row) centres of every pixel."""
    i, j = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5, indexing="xy")
    return np.stack([i, j], -1)


def _border_pixels(cam, n: int = 64) -> np.ndarray:
    """``[4n, 2]`` points along the image border (corners included), where distortion is largest."""
    t = np.linspace(0.0, 1.0, n)
    w, h = float(cam.w), float(cam.h)
    return np.concatenate(
        [
            np.stack([t * w, 0 * t], -1),
            np.stack([t * w, h + 0 * t], -1),
            np.stack([0 * t, t * h], -1),
            np.stack([w + 0 * t, t * h], -1),
        ]
    )


def check_invertible(cam, d: Distortion, where: str) -> None:
    """Refuse a distortion that is not one to one over the image.

    The map must invert at every border pixel (Newton converges and the round trip lands within
    :data:`ROUND_TRIP_TOL_PX`), and its Jacobian must stay positive on every ray from the centre out
    to the undistorted border: a fold (a barrel term so strong that the image turns back on itself)
    would send two directions to one pixel.

    Raises:
        CameraError: naming ``where``, the coefficients and the pixel where the model fails.
    """
    if d.is_identity:
        return
    border = _border_pixels(cam)
    xy, ok = undistort(normalised_from_pixels(border, cam), d)
    back = pixels_from_normalised(distort(xy, d), cam)
    err = np.linalg.norm(back - border, axis=-1)
    bad = ~ok | ~(err <= ROUND_TRIP_TOL_PX)
    if not bad.any():
        s = np.linspace(0.0, 1.0, 65)[:, None, None]  # [65, 1, 1] fractions along each ray
        j = distortion_jacobian(s * xy[None], d)  # [65, 4n, 2, 2]
        det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
        bad = ~(det > 0).all(0)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise CameraError(
            f"{where}: the lens distortion {d.as_json()} is not one to one over the "
            f"{cam.w} x {cam.h} image (it folds or cannot be inverted near pixel "
            f"({border[k, 0]:.0f}, {border[k, 1]:.0f})); "
            "no real lens maps two directions to one pixel"
        )


def ideal_coverage(cam, d: Distortion) -> tuple[float, float, float, float]:
    """``(x_min, x_max, y_min, y_max)`` of the ideal normalised plane that the distorted image sees
    (its undistorted border): what a wider pinhole must cover to render the distorted image."""
    xy, _ = undistort(normalised_from_pixels(_border_pixels(cam), cam), d)
    return (
        float(xy[:, 0].min()),
        float(xy[:, 0].max()),
        float(xy[:, 1].min()),
        float(xy[:, 1].max()),
    )


def directions_opencv(cam, d: Distortion) -> np.ndarray:
    """``[h, w, 3]`` OpenCV-camera ray directions (z = 1) through the pixel centres of the distorted
    camera: each pixel undistorted onto the ideal plane."""
    xy, _ = undistort(normalised_from_pixels(pixel_centres(cam), cam), d)
    return np.concatenate([xy, np.ones_like(xy[..., :1])], -1)


def sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``img`` ``[h, w, c]`` at pixel coordinates ``uv`` ``[..., 2]`` (pixel
    centres at +0.5); points outside the image take the nearest edge value. Returns ``[..., c]``,
    computed in float32 for a float32 image (8-bit output loses nothing), else in float64."""
    h, w = img.shape[:2]
    dt = np.float32 if img.dtype == np.float32 else np.float64
    x = np.clip(np.asarray(uv[..., 0], dt) - dt(0.5), 0.0, w - 1.0)
    y = np.clip(np.asarray(uv[..., 1], dt) - dt(0.5), 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), max(w - 2, 0))  # x >= 0: truncation is the floor
    y0 = np.minimum(y.astype(np.int64), max(h - 2, 0))
    fx, fy = (x - x0).astype(dt)[..., None], (y - y0).astype(dt)[..., None]
    flat = np.asarray(img, dt).reshape(h * w, -1)  # [h*w, c]: one gather per corner
    i00 = y0 * w + x0
    dx, dy = np.minimum(x0 + 1, w - 1) - x0, (np.minimum(y0 + 1, h - 1) - y0) * w
    top = flat[i00] + (flat[i00 + dx] - flat[i00]) * fx
    bottom = flat[i00 + dy] + (flat[i00 + dy + dx] - flat[i00 + dy]) * fx
    return (top + (bottom - top) * fy).reshape(*uv.shape[:-1], *img.shape[2:])


@functools.lru_cache(maxsize=4)
def undistortion_lookup(cam, d: Distortion, out) -> np.ndarray:
    """Where each pixel centre of the pinhole ``out`` lies in the image of the distorted camera
    ``(cam, d)``: ``[h', w', 2]`` pixel coordinates, read-only (kept for the next image of the
    same camera)."""
    xy = normalised_from_pixels(pixel_centres(out), out)  # [h', w', 2] ideal plane
    uv = pixels_from_normalised(distort(xy, d), cam)
    uv.flags.writeable = False
    return uv


def undistort_image(img: np.ndarray, cam, d: Distortion, out=None) -> np.ndarray:
    """The image ``[h, w, c]`` of the distorted camera ``(cam, d)`` resampled into the pinhole
    ``out`` (default: the undistorted pinhole, same size): each output pixel centre is distorted
    into the input and looked up bilinearly. Pixels outside the input take the nearest edge value;
    the default ``out`` keeps the centre field of view, and its corners may show that clamping."""
    return sample_bilinear(img, undistortion_lookup(cam, d, out or cam)).astype(img.dtype)


def distorted_from_pinhole(img: np.ndarray, src, cam, d: Distortion, sub: int = 1) -> np.ndarray:
    """Render the distorted camera ``(cam, d)`` from an ideal pinhole image ``img`` of camera
    ``src`` that covers it (see :func:`ideal_coverage`): each output pixel averages ``sub x sub``
    points of its footprint, each undistorted onto the ideal plane and looked up bilinearly in
    ``img``."""
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    acc = np.zeros((cam.h, cam.w, img.shape[2]))
    centres = pixel_centres(cam)
    for oy in offsets:
        for ox in offsets:
            xy, _ = undistort(normalised_from_pixels(centres + np.array([ox, oy]), cam), d)
            acc += sample_bilinear(img, pixels_from_normalised(xy, src))
    return (acc / (sub * sub)).astype(np.float32)
