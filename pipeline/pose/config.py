"""The pose stage's configuration and its error (shared by its modules)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pipeline.core.errors import ConfigError, NerflabError
from pipeline.pose import confidence as conf


class PoseError(NerflabError, RuntimeError):
    """The pose stage cannot produce a trustworthy dataset; the message says why and what helps."""


class NoKnownIntrinsicsError(PoseError):
    """Known intrinsics were asked for, and the input has none."""


# the camera models a user names, as COLMAP spells them, and the ``camera_model`` setting of each
CAMERA_MODELS = {
    "auto": "auto",
    "PINHOLE": "pinhole",
    "SIMPLE_RADIAL": "simple_radial",
    "RADIAL": "radial",
    "OPENCV": "opencv",
}


def camera_model_setting(name: str) -> str:
    """The ``camera_model`` setting of a camera model named as COLMAP spells it, in either case
    (``RADIAL`` and ``radial`` give ``"radial"``; ``auto`` gives ``"auto"``).

    Raises:
        ConfigError: a name that is none of :data:`CAMERA_MODELS`, naming the choices.
    """
    setting = {k.lower(): v for k, v in CAMERA_MODELS.items()}.get(name.strip().lower())
    if setting is None:
        raise ConfigError(
            f"unknown camera model {name!r}; choose one of {', '.join(CAMERA_MODELS)} (as COLMAP "
            "spells them, in either case)"
        )
    return setting


HELP = (
    "what usually helps: more texture on the object, more views (or higher resolution), "
    "exhaustive matching, or the other mapper (global or incremental)"
)


@dataclass(frozen=True)
class PoseConfig:
    """Settings of the pose stage (:func:`pipeline.pose.stage.run_pose`).

    Camera model (``camera_model``; one camera shared by all images, COLMAP ``CameraMode.SINGLE``):
    ``pinhole``; ``simple_radial`` (f, cx, cy, k1, mapped with it); ``radial`` (f, cx, cy, k1, k2)
    and ``opencv`` (fx, fy, cx, cy, k1, k2, p1, p2): the PINHOLE reconstruction's camera turned
    RADIAL or OPENCV and refined, with the poses and points, by one bundle adjustment over the same
    observations, and kept as asked; ``auto`` refines both RADIAL (one focal length, k1, k2: square
    pixels) and OPENCV the same way, takes RADIAL unless OPENCV lowers its error by ``opencv_gain``
    more, and keeps the distortion only when it lowers the mean
    reprojection error by at least ``distortion_gain`` (a fraction), so a lens the images do not
    constrain stays a pinhole. The errors and the choice are recorded (``camera_model`` in
    pose_report.json and meta.json). Known intrinsics (``intrinsics="known"``) are kept fixed, their
    distortion too: a transforms.json with k1..p2 gives a fixed OPENCV camera (``auto``), and
    ``simple_radial`` / ``radial`` / ``opencv`` with a distortion-free file refine only the
    distortion. Users name the models as COLMAP spells them (:func:`camera_model_setting`)
    (docs/decisions.md#pipeline-pose-camera-model).

    Undistortion (``undistort``), when the recovered (or known) camera has distortion:

    * ``images``: every image (and mask) is resampled into the *undistorted pinhole* (same fl_x,
      fl_y, cx, cy, no distortion; :func:`~pipeline.core.distortion.undistort_image`, bilinear, the
      corners clamp to the edge), written as PNG, and transforms.json says
      ``"camera_model": "PINHOLE"`` (the lens is kept under ``undistorted_from``): downstream sees a
      pinhole.
    * ``rays``: the original images are copied unchanged and transforms.json carries
      ``"camera_model": "OPENCV"`` and all six keys ``k1 k2 k3 k4 p1 p2``: the nerf stage bends each
      ray through the lens (:class:`~pipeline.core.conventions.Pinhole` ``.distortion``). No
      resampling, so no blur, but every consumer must apply the distortion.

    Blurry frames (``reject_blurry``; None: on for a bare folder of images, off for a dataset with
    transforms.json; :mod:`pipeline.pose.sharpness`): a view is not given to COLMAP when both its
    edges are blurred by at least ``blur_min_px`` (the Gaussian sigma, in pixels, that turns a step
    into its edges, in their blurriest orientation; content-independent) and its sharpness is below
    ``blur_min_ratio`` of its neighbours' median in name order; every view's blur, sharpness and
    verdict is in pose_report.json (``blur``).

    Pose confidence (``confidence``; :mod:`pipeline.pose.confidence`): a registered pose is trusted
    only when the raw verified matches of the database fit it (epipolar agreement); the other mapper
    maps the same database and is compared view by view (Sim(3)-aligned rotation and centre
    differences). When the chosen mapper's reconstruction fails the check, the other one is kept if
    it is better (more trusted views). Distrusted views are dropped from the dataset
    (``distrusted="drop"``) or kept and marked ``"pose_trusted": false`` in transforms.json
    (``"flag"``). The per-view table is ``confidence`` in pose_report.json; with ``drop`` the run
    fails when the trusted views are not a majority of the views (fewer than ``min_registered`` of
    them: a warning).
    """

    # the mapper asked for (the check may fall back to the other)
    mapper: Literal["global", "incremental"] = "global"
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    # known: the fixed camera of transforms.json (its distortion too)
    intrinsics: Literal["known", "estimate"] = "known"
    # the shared camera (see above)
    camera_model: Literal["auto", "pinhole", "simple_radial", "radial", "opencv"] = "auto"
    # auto keeps distortion when it lowers the mean reprojection error by this fraction (a lens the
    # images do not show moves it by -2 % to +2 %; phone photos' -8 %: docs/results/pose.md)
    distortion_gain: float = 0.05
    # auto takes OPENCV over RADIAL when its error is lower by this fraction
    opencv_gain: float = 0.03
    # how a lens with distortion reaches the nerf stage (see above)
    undistort: Literal["images", "rays"] = "images"
    # drop blurry views before matching; None: on for a bare folder of images
    reject_blurry: bool | None = None
    blur_min_px: float = 0.7  # blurry: edges blurred by at least this (Gaussian sigma, pixels),
    blur_min_ratio: float = 0.7  # and a sharpness below this fraction of the neighbours' median
    confidence: bool = True  # the truth-free pose check (and the second mapper it needs)
    distrusted: Literal["drop", "flag"] = "drop"  # what happens to a view the check does not trust
    # thresholds of the check
    check: conf.ConfidenceConfig = field(default_factory=conf.ConfidenceConfig)
    seed: int = 0
    # SIFT runs on each image scaled to at most this many pixels a side (COLMAP's max_image_size)
    sfm_max_side: int = 1600
    min_registered: float = 0.9  # fail when fewer than this fraction of views register
    max_rotation_deg: float = 2.0  # a view is correct when its rotation error is below this ...
    max_centre_error: float = 0.05  # ... and its centre error below this fraction of scene radius
    aabb_percentile: float = 1.0  # sparse points outside these percentiles per axis are ignored
    # the box grows by this fraction of its size per side (sides that few cameras see carry few
    # points: a tight box cuts them off; docs/results/pipeline-modules.md#pose-scene-box)
    aabb_margin: float = 0.25
