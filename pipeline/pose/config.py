"""The pose stage's configuration and its error (shared by its modules)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pipeline.core.errors import NerflabError
from pipeline.pose import confidence as conf


class PoseError(NerflabError, RuntimeError):
    """The pose stage cannot produce a trustworthy dataset; the message says why and what helps."""


class NoKnownIntrinsicsError(PoseError):
    """Known intrinsics were asked for, and the input has none."""


HELP = (
    "what usually helps: more texture on the object, more views (or higher resolution), "
    "exhaustive matching, or the other mapper (global or incremental)"
)


@dataclass(frozen=True)
class PoseConfig:
    mapper: Literal["global", "incremental"] = (
        "global"  # the mapper asked for (the check may fall back to the other)
    )
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    intrinsics: Literal["known", "estimate"] = (
        "known"  # known: the fixed camera of transforms.json (its distortion too)
    )
    camera_model: Literal["auto", "pinhole", "simple_radial", "opencv"] = (
        "auto"  # the shared camera (module docstring)
    )
    distortion_gain: float = (
        0.15  # auto keeps distortion when it lowers the mean reprojection error by this fraction
    )
    opencv_gain: float = (
        0.03  # auto takes OPENCV over RADIAL when its error is lower by this fraction
    )
    undistort: Literal["images", "rays"] = (
        "images"  # how a lens with distortion reaches the nerf stage (docstring)
    )
    reject_blurry: bool | None = (
        None  # drop blurry views before matching; None: on for a bare folder of images
    )
    blur_min_ratio: float = 0.55  # blurry: sharpness below this fraction of the neighbours' median
    confidence: bool = True  # the truth-free pose check (and the second mapper it needs)
    distrusted: Literal["drop", "flag"] = "drop"  # what happens to a view the check does not trust
    check: conf.ConfidenceConfig = field(
        default_factory=conf.ConfidenceConfig
    )  # thresholds of the check
    seed: int = 0
    min_registered: float = 0.9  # fail when fewer than this fraction of views register
    max_rotation_deg: float = 2.0  # a view is correct when its rotation error is below this ...
    max_centre_error: float = (
        0.05  # ... and its centre error below this fraction of the scene radius
    )
    aabb_percentile: float = 1.0  # sparse points outside these percentiles per axis are ignored
    aabb_margin: float = 0.25  # the box grows by this fraction of its size per side (sides that few
