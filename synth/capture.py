"""Camera-side capture artefacts, applied to a clean linear render: exposure and white-balance drift
between views, sensor noise. Pure functions of the image, the view's parameters and a seed.

Model (linear RGB, the scene-referred radiance the renderer writes, before the sRGB curve and
quantisation):

* exposure: a per-view gain ``2^e`` with ``e ~ U(-exposure_stops, +exposure_stops)``;
* white balance: per-channel multipliers ``(1 + w_r, 1, 1 + w_b)`` with ``w ~ U(-white_balance,
  +white_balance)`` (green is the reference channel, as a camera's white balance leaves it);
* sensor noise, Poisson-Gaussian (the heteroscedastic model of Foi et al. 2008): a pixel of exposed
  value ``x`` reads ``x + n`` with ``n ~ N(0, shot * x + read^2)``; ``shot`` is the variance per unit
  of signal (1 / full-well in these units), ``read`` the read-noise standard deviation.

The recorded truth of each view is its gain, its white-balance multipliers and the noise parameters,
so an evaluation can undo the drift exactly or fit it (``exposure_gain`` x ``white_balance`` is the
per-view colour transform a per-image appearance model must find).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline.core.errors import NerflabError


class CaptureError(NerflabError, ValueError):
    """A capture setting outside its meaningful range."""


@dataclass(frozen=True)
class CaptureSpec:
    exposure_stops: float = 0.0  # per-view exposure drift: gain 2^U(-s, s) (0: none)
    white_balance: float = 0.0  # per-view red/blue multiplier drift: 1 + U(-w, w) (0: none)
    noise_shot: float = 0.0  # variance of the sensor noise per unit of linear signal (0: none)
    noise_read: float = 0.0  # standard deviation of the signal-independent read noise (0: none)

    def validate(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value) or value < 0:
                raise CaptureError(f"capture.{name} must be a finite number >= 0, got {value}")
        if self.exposure_stops > 4:
            raise CaptureError(f"capture.exposure_stops must be at most 4 stops (a 16x gain), got {self.exposure_stops}")
        if self.white_balance >= 1:
            raise CaptureError(f"capture.white_balance must be below 1 (a multiplier 1 - w > 0), got {self.white_balance}")

    @property
    def active(self) -> bool:
        return any(v > 0 for v in asdict(self).values())


@dataclass(frozen=True)
class ViewCapture:
    """The true artefact parameters of one view."""

    exposure_gain: float  # 2^e
    white_balance: tuple[float, float, float]  # per-channel multipliers (green 1)
    noise_shot: float
    noise_read: float
    seed: int  # of the noise draw

    @property
    def colour_gain(self) -> np.ndarray:
        """``[3]`` the per-channel linear gain of the view (exposure x white balance)."""
        return self.exposure_gain * np.asarray(self.white_balance)


def view_captures(spec: CaptureSpec, n_views: int, seed: int) -> list[ViewCapture]:
    """The parameters of every view, drawn from ``seed`` (the same views always get the same drift)."""
    spec.validate()
    rng = np.random.default_rng([seed, 0xCA97])
    e = rng.uniform(-spec.exposure_stops, spec.exposure_stops, n_views)
    w = rng.uniform(-spec.white_balance, spec.white_balance, (n_views, 2))
    noise_seeds = rng.integers(0, 2**31 - 1, n_views)
    return [ViewCapture(float(2.0 ** e[k]), (float(1 + w[k, 0]), 1.0, float(1 + w[k, 1])), spec.noise_shot,
                        spec.noise_read, int(noise_seeds[k])) for k in range(n_views)]


def apply_capture(rgb: np.ndarray, view: ViewCapture) -> np.ndarray:
    """``[h, w, 3]`` linear RGB as the view's camera records it (gain, white balance, noise), clipped
    below at 0 (a sensor reads no negative light); values above 1 are left to the tone curve's clip."""
    x = rgb.astype(np.float64) * view.colour_gain
    if view.noise_shot > 0 or view.noise_read > 0:
        sigma = np.sqrt(view.noise_shot * np.maximum(x, 0.0) + view.noise_read**2)
        x = x + sigma * np.random.default_rng(view.seed).standard_normal(x.shape)
    return np.maximum(x, 0.0).astype(np.float32)


def captures_json(views: list[ViewCapture]) -> list[dict]:
    """The truth of every view, for meta.json."""
    return [asdict(v) for v in views]
