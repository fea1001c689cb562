"""Camera-side capture artefacts: the optics and shutter the renderer simulates (lens distortion,
motion blur, defocus) and what the sensor does to a linear render (exposure and white-balance drift
between views, sensor noise). Pure functions of the spec, the view's parameters and a seed.

Optics and shutter (applied while rendering, see :mod:`synth.dataset`):

* lens distortion: OpenCV ``k1, k2, p1, p2`` (:mod:`pipeline.core.distortion`); the image is an
  ideal wider pinhole render at twice the pixel density resampled through the model, 2 x 2 points
  per pixel; the truth keeps the distorted camera and its undistorted pinhole;
* motion blur (:func:`shutter_poses`): the camera translates in its image plane during the shutter,
  by a length that moves the point it looks at by ``motion_blur_px`` pixels, in a random direction
  per view; a fraction ``blurry_views`` of the views is shaken ``SHAKE_FACTOR`` times harder (the
  frames a blur filter should reject); the shutter is centred on the recorded pose;
* defocus: a thin lens of ``aperture_radius`` (scene units) focused at ``focus_distance`` (0: the
  distance to the rig's target).

Sensor model (:func:`apply_capture`; linear RGB, the scene-referred radiance the renderer writes,
before the sRGB curve and quantisation): a per-view exposure gain ``2^e``,
``e ~ U(-exposure_stops, +exposure_stops)``; white-balance multipliers ``(1 + w_r, 1, 1 + w_b)``,
``w ~ U(-white_balance, +white_balance)`` (green is the reference channel, as a camera's white
balance leaves it); Poisson-Gaussian noise (Foi et al. 2008): a pixel of exposed value ``x`` reads
``x + n``, ``n ~ N(0, shot * x + read^2)`` (``shot`` the variance per unit of signal, 1 / full-well
in these units; ``read`` the read-noise standard deviation). A view's truth (:class:`ViewCapture`)
holds its gain, multipliers and noise parameters, so an evaluation can undo the drift exactly or
fit it (``exposure_gain`` x ``white_balance`` is the transform a per-image appearance must find).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.core.distortion import Distortion
from pipeline.core.errors import NerflabError


class CaptureError(NerflabError, ValueError):
    """A capture setting outside its meaningful range."""


SHAKE_FACTOR = 8.0  # a blurry view's motion, in multiples of motion_blur_px
SHUTTER_STEPS = 8  # sub-frames averaged over the shutter of a moving camera


@dataclass(frozen=True)
class CaptureSpec:
    exposure_stops: float = 0.0  # per-view exposure drift: gain 2^U(-s, s) (0: none)
    white_balance: float = 0.0  # per-view red/blue multiplier drift: 1 + U(-w, w) (0: none)
    noise_shot: float = 0.0  # variance of the sensor noise per unit of linear signal (0: none)
    noise_read: float = 0.0  # standard deviation of the signal-independent read noise (0: none)
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # OpenCV k1, k2, p1, p2
    motion_blur_px: float = 0.0  # blur length at the target during the shutter, pixels (0: none)
    blurry_views: float = 0.0  # fraction of views shaken SHAKE_FACTOR times harder
    aperture_radius: float = 0.0  # thin lens aperture radius, scene units (0: pinhole, no defocus)
    focus_distance: float = 0.0  # thin lens focus distance (0: the distance to the rig's target)

    def validate(self) -> None:
        for name, value in asdict(self).items():
            if name == "distortion":
                if len(value) != 4 or not all(math.isfinite(v) for v in value):
                    raise CaptureError(
                        "capture.distortion must be four finite numbers k1, k2, p1, p2, "
                        f"got {value}"
                    )
                continue
            if not np.isfinite(value) or value < 0:
                raise CaptureError(f"capture.{name} must be a finite number >= 0, got {value}")
        if self.blurry_views > 1:
            raise CaptureError(
                f"capture.blurry_views is a fraction of the views (0..1), got {self.blurry_views}"
            )
        if self.exposure_stops > 4:
            raise CaptureError(
                "capture.exposure_stops must be at most 4 stops (a 16x gain), "
                f"got {self.exposure_stops}"
            )
        if self.white_balance >= 1:
            raise CaptureError(
                "capture.white_balance must be below 1 (a multiplier 1 - w > 0), "
                f"got {self.white_balance}"
            )

    @property
    def active(self) -> bool:
        return any(
            v != 0 for v in (*asdict(self).values(), *self.distortion) if not isinstance(v, tuple)
        )

    @property
    def sensor_active(self) -> bool:
        """Whether anything acts on the rendered radiance (drift, noise)."""
        return any(
            v > 0
            for v in (self.exposure_stops, self.white_balance, self.noise_shot, self.noise_read)
        )

    @property
    def lens(self):
        """The :class:`~pipeline.core.distortion.Distortion` of the lens."""
        k1, k2, p1, p2 = self.distortion
        return Distortion(k1=k1, k2=k2, p1=p1, p2=p2)


@dataclass(frozen=True)
class ViewCapture:
    """The true artefact parameters of one view."""

    exposure_gain: float  # 2^e
    white_balance: tuple[float, float, float]  # per-channel multipliers (green 1)
    noise_shot: float
    noise_read: float
    seed: int  # of the noise draw
    motion_px: float = 0.0  # blur length at the target during the shutter, pixels
    motion_dir: tuple[float, float] = (1.0, 0.0)  # its direction on the image (right, down)

    @property
    def colour_gain(self) -> np.ndarray:
        """``[3]`` the per-channel linear gain of the view (exposure x white balance)."""
        return self.exposure_gain * np.asarray(self.white_balance)


def view_captures(spec: CaptureSpec, n_views: int, seed: int) -> list[ViewCapture]:
    """The parameters of every view, drawn from ``seed`` (the same views always get the same
    drift)."""
    spec.validate()
    rng = np.random.default_rng([seed, 0xCA97])
    e = rng.uniform(-spec.exposure_stops, spec.exposure_stops, n_views)
    w = rng.uniform(-spec.white_balance, spec.white_balance, (n_views, 2))
    noise_seeds = rng.integers(0, 2**31 - 1, n_views)
    # drawn from their own stream, so that adding blur leaves every other view parameter as it was
    blur_rng = np.random.default_rng([seed, 0xB1A])
    angle = blur_rng.uniform(0.0, 2.0 * np.pi, n_views)
    shaken = np.zeros(n_views, bool)
    shaken[blur_rng.permutation(n_views)[: int(round(spec.blurry_views * n_views))]] = True
    length = spec.motion_blur_px * np.where(shaken, SHAKE_FACTOR, 1.0)
    return [
        ViewCapture(
            float(2.0 ** e[k]),
            (float(1 + w[k, 0]), 1.0, float(1 + w[k, 1])),
            spec.noise_shot,
            spec.noise_read,
            int(noise_seeds[k]),
            float(length[k]),
            (float(np.cos(angle[k])), float(np.sin(angle[k]))),
        )
        for k in range(n_views)
    ]


def shutter_poses(
    world_from_cam: np.ndarray,
    view: ViewCapture,
    target_distance: float,
    focal_px: float,
    steps: int = SHUTTER_STEPS,
) -> np.ndarray:
    """``[steps, 4, 4]`` OpenGL camera-to-world poses over the shutter of a moving camera.

    The camera is translated in its image plane so that a point at ``target_distance`` moves
    ``view.motion_px`` pixels, centred on ``world_from_cam`` (one pose, the recorded one, when the
    camera does not move)."""
    if view.motion_px <= 0:
        return np.asarray(world_from_cam, np.float64)[None]
    length = view.motion_px * target_distance / focal_px  # scene units
    right, down = view.motion_dir
    axis_world = world_from_cam[:3, :3] @ np.array([right, -down, 0.0])  # OpenGL camera: +Y up
    s = (np.arange(steps) + 0.5) / steps - 0.5  # [steps] in (-1/2, 1/2)
    poses = np.repeat(np.asarray(world_from_cam, np.float64)[None], steps, 0)
    poses[:, :3, 3] += s[:, None] * length * axis_world
    return poses


def apply_capture(rgb: np.ndarray, view: ViewCapture) -> np.ndarray:
    """``[h, w, 3]`` linear RGB as the view's camera records it (gain, white balance, noise).

    Clipped below at 0 (a sensor reads no negative light); values above 1 are left to the tone
    curve's clip."""
    x = rgb.astype(np.float64) * view.colour_gain
    if view.noise_shot > 0 or view.noise_read > 0:
        sigma = np.sqrt(view.noise_shot * np.maximum(x, 0.0) + view.noise_read**2)
        x = x + sigma * np.random.default_rng(view.seed).standard_normal(x.shape)
    return np.maximum(x, 0.0).astype(np.float32)


def captures_json(views: list[ViewCapture]) -> list[dict]:
    """The truth of every view, for meta.json."""
    return [asdict(v) for v in views]
