"""Camera paths for videos and the viewer, derived from the training cameras (pure numpy).

Notation: poses are ``[4, 4]`` OpenGL ``world_from_cam`` (camera +X right, +Y up, looking down -Z;
:mod:`pipeline.core.conventions`). ``c_i`` are the training cameras' centres, ``p`` the centre the
path circles (the run's box centre), ``u`` the *mean up*: the normalised mean of the cameras' +Y
axes (world directions). Relative to ``p`` a camera has distance ``d_i = |c_i - p|``, height
``h_i = (c_i - p) . u``, elevation ``e_i = arcsin(h_i / d_i)``, and an azimuth measured in the
plane perpendicular to ``u`` from the first camera's direction.

Paths (every camera looks at ``p`` with up ``u``, :func:`pipeline.core.conventions.look_at_opengl`):

* :func:`orbit_poses`: a circle about the axis through ``p`` along ``u`` at the mean distance
  ``d = mean(d_i)`` and the mean height ``h = mean(h_i)`` (horizontal radius ``sqrt(d^2 - h^2)``),
  starting at the first camera's azimuth; frame ``k`` of ``n`` at azimuth ``2 pi k / n`` (the end
  point is left out, so the video loops without a repeated frame).
* :func:`spiral_poses`: mip-NeRF 360's render path for scenes shot all around (its
  ``generate_ellipse_path``, with a circle for the ellipse): at distance ``d`` the elevation
  ``e(theta) = e_lo + (e_hi - e_lo) (1 - cos theta) / 2`` sweeps once per revolution between the
  cameras' low and high elevation (10th and 90th percentile), so the loop closes.
* :func:`dolly_poses`: straight towards ``p`` along the first camera's direction, from
  :data:`DOLLY_FROM` to :data:`DOLLY_TO` times ``d`` at equal steps (footprints shrink on the way).

Example: ``orbit_poses(poses, np.zeros(3), 30)`` is ``[30, 4, 4]``.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

from pipeline.core.conventions import DOLLY_FROM, DOLLY_TO, dolly_line, look_at_opengl

MIN_HORIZONTAL = 1e-6  # a horizontal direction shorter than this (relative) is degenerate


class CameraRing(NamedTuple):
    """Where the training cameras sit about a centre ``p`` (see the module notation)."""

    centre: np.ndarray  # [3] p
    up: np.ndarray  # [3] u, unit
    axis0: np.ndarray  # [3] unit, perpendicular to u: azimuth 0 (towards the first camera)
    axis1: np.ndarray  # [3] unit, u x axis0: azimuth pi / 2
    distances: np.ndarray  # [n] d_i
    elevations: np.ndarray  # [n] e_i, radians


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < MIN_HORIZONTAL:
        raise ValueError(f"{what} is degenerate (length {n}); got {v.tolist()}")
    return v / n


def mean_up(poses: np.ndarray) -> np.ndarray:
    """``[3]`` the normalised mean of the cameras' up axes (column 1 of ``world_from_cam``)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not len(poses):
        raise ValueError(
            f"poses must be [n, 4, 4] world_from_cam with n >= 1; got shape {poses.shape}"
        )
    return _unit(poses[:, :3, 1].mean(0), "the mean of the cameras' up axes")


def camera_ring(poses: np.ndarray, centre) -> CameraRing:
    """The training cameras' distances, elevations and azimuth frame about ``centre`` (module
    notation).

    Args:
        poses: ``[n, 4, 4]`` OpenGL ``world_from_cam``.
        centre: ``[3]`` the point the path circles.
    """
    up = mean_up(poses)
    p = np.asarray(centre, np.float64).reshape(3)
    rel = np.asarray(poses, np.float64)[:, :3, 3] - p  # [n, 3]
    dist = np.linalg.norm(rel, axis=1)
    if not (dist > 0).all():
        raise ValueError(f"a training camera sits at the path's centre {p.tolist()}")
    heights = rel @ up
    horizontal = rel - heights[:, None] * up
    # azimuth 0: the first camera with a horizontal offset (one straight above the centre has none)
    k = int(np.argmax(np.linalg.norm(horizontal, axis=1) > MIN_HORIZONTAL * dist))
    h0 = horizontal[k]
    if np.linalg.norm(h0) <= MIN_HORIZONTAL * dist[k]:
        # every camera on the axis: any perpendicular
        h0 = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    axis0 = _unit(h0, "the azimuth-0 direction")
    axis1 = np.cross(up, axis0)
    elev = np.arcsin(np.clip(heights / dist, -1.0, 1.0))
    return CameraRing(p, up, axis0, axis1, dist, elev)


def _ring_poses(
    ring: CameraRing, distance: float, elevations: np.ndarray, azimuths: np.ndarray
) -> np.ndarray:
    """``[n, 4, 4]`` cameras at ``distance`` from the centre, at the given elevations and azimuths
    (radians, ``[n]`` each), looking at the centre with the ring's up."""
    out = []
    for e, a in zip(elevations, azimuths):
        direction = (
            np.cos(e) * (np.cos(a) * ring.axis0 + np.sin(a) * ring.axis1) + np.sin(e) * ring.up
        )
        out.append(look_at_opengl(ring.centre + distance * direction, ring.centre, ring.up))
    return np.stack(out) if out else np.zeros((0, 4, 4))


def orbit_poses(poses: np.ndarray, centre, n: int) -> np.ndarray:
    """``[n, 4, 4]`` a circle about ``centre`` at the training cameras' mean distance and height.

    Args:
        poses: ``[m, 4, 4]`` OpenGL ``world_from_cam`` of the training cameras.
        centre: ``[3]`` the point circled and looked at (the run's box centre).
        n: frames; frame ``k`` at azimuth ``2 pi k / n`` from the first training camera's.

    Returns:
        ``[n, 4, 4]`` OpenGL ``world_from_cam``: every camera at distance ``d = mean(d_i)`` from
        ``centre`` and height ``h = mean(h_i)`` along the mean up ``u``, looking at ``centre``.
    """
    if n < 1:
        raise ValueError(f"an orbit needs 1 or more frames, got {n}")
    ring = camera_ring(poses, centre)
    d = float(ring.distances.mean())
    h = float(np.clip((ring.distances * np.sin(ring.elevations)).mean(), -d, d))
    elevation = np.full(n, np.arcsin(h / d))
    return _ring_poses(ring, d, elevation, 2 * np.pi * np.arange(n) / n)


def spiral_poses(
    poses: np.ndarray, centre, n: int, low: float = 10.0, high: float = 90.0
) -> np.ndarray:
    """``[n, 4, 4]`` one revolution about ``centre`` whose elevation rises from the cameras' ``low``
    to their ``high`` percentile elevation and back (mip-NeRF 360's ellipse path; module docstring).

    Args:
        poses: ``[m, 4, 4]`` OpenGL ``world_from_cam`` of the training cameras.
        centre: ``[3]`` the point circled and looked at.
        n: frames; frame ``k`` at azimuth ``theta = 2 pi k / n``, elevation
            ``e_lo + (e_hi - e_lo) (1 - cos theta) / 2``.
        low, high: the percentiles of the training elevations that bound the sweep.
    """
    if n < 1:
        raise ValueError(f"a spiral needs 1 or more frames, got {n}")
    ring = camera_ring(poses, centre)
    e_lo, e_hi = np.percentile(ring.elevations, [low, high])
    theta = 2 * np.pi * np.arange(n) / n
    return _ring_poses(
        ring, float(ring.distances.mean()), e_lo + (e_hi - e_lo) * (1 - np.cos(theta)) / 2, theta
    )


def dolly_poses(
    poses: np.ndarray, centre, n: int, start: float = DOLLY_FROM, end: float = DOLLY_TO
) -> np.ndarray:
    """``[n, 4, 4]`` the dolly of the module docstring
    (:func:`pipeline.core.conventions.dolly_line` at the mean distance ``d``, with up ``u``)."""
    ring = camera_ring(poses, centre)
    towards = _unit(
        np.asarray(poses, np.float64)[0, :3, 3] - ring.centre, "the first camera's direction"
    )
    return dolly_line(ring.centre, towards, float(ring.distances.mean()), n, start, end, ring.up)


PathKind = Literal["orbit", "spiral", "dolly"]
PATH_KINDS: tuple[PathKind, ...] = ("orbit", "spiral", "dolly")


def path_poses(kind: PathKind, poses: np.ndarray, centre, n: int) -> np.ndarray:
    """``[n, 4, 4]`` the path ``kind`` (:func:`orbit_poses`, :func:`spiral_poses` or
    :func:`dolly_poses`) of the training ``poses``."""
    if kind == "orbit":
        return orbit_poses(poses, centre, n)
    if kind == "spiral":
        return spiral_poses(poses, centre, n)
    if kind == "dolly":
        return dolly_poses(poses, centre, n)
    raise ValueError(f"unknown camera path {kind!r} (known: {', '.join(PATH_KINDS)})")
