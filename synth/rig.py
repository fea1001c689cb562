"""Camera rigs (where the cameras are) and train/val/test splits.

All poses are camera-to-world matrices in the OpenGL convention (:mod:`pipeline.core.conventions`);
the world is +Z up unless the rig's ``up`` says otherwise. The multi-scale benchmark's rig
(:func:`two_orbit_poses`) puts the rig's views on two spheres about the target, the near one at
``radius`` and the far one at ``far_factor * radius``; its dolly (:func:`dolly_poses`) moves one
camera along a straight line towards the target.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pipeline.core.conventions import dolly_line, holdout_split, look_at_opengl
from synth.scene import CameraSpec, SceneError, SplitSpec

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def _up_basis(up) -> np.ndarray:
    """Orthonormal ``[3, 3]`` matrix whose third column is ``up`` (world frame of the rig)."""
    z = np.asarray(up, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def unit_directions(spec: CameraSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n, 3]`` unit vectors from the target towards the cameras, in the rig's up frame."""
    if spec.rig in ("sphere", "hemisphere"):
        z_lo = -1.0 if spec.rig == "sphere" else math.sin(math.radians(spec.min_elevation_deg))
        if spec.sampling == "fibonacci":
            k = np.arange(n) + 0.5
            z = 1.0 - k / n * (1.0 - z_lo)  # equal-area bands from the pole down to z_lo
            phi = k * GOLDEN_ANGLE
        else:  # stratified: one uniform sample per equal-area stratum in z, jittered azimuth
            z = 1.0 - (np.arange(n) + rng.random(n)) / n * (1.0 - z_lo)
            phi = rng.uniform(0.0, 2 * math.pi, n)
        r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
        d = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    elif spec.rig == "orbit":
        phi = np.arange(n) / n * 2 * math.pi
        el = np.full(n, math.radians(spec.elevation_deg))
        d = np.stack([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)], -1)
    elif spec.rig == "spiral":
        s = np.arange(n) / max(n, 1)
        phi = s * spec.spiral_turns * 2 * math.pi
        el = np.radians(spec.elevation_deg + spec.spiral_amplitude_deg * np.sin(2 * math.pi * s))
        d = np.stack([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)], -1)
    else:
        raise SceneError(f"unknown camera rig {spec.rig!r}")
    return d @ _up_basis(spec.up).T


def camera_poses(spec: CameraSpec, n: int, seed: int = 0) -> np.ndarray:
    """``[n, 4, 4]`` OpenGL camera-to-world poses looking at the rig's target."""
    if n <= 0:
        raise SceneError(f"the number of views must be positive, got {n}")
    rng = np.random.default_rng(seed)
    target = np.asarray(spec.target, np.float64)
    eyes = target + spec.radius * unit_directions(spec, n, rng)
    return np.stack([look_at_opengl(e, target, spec.up) for e in eyes])


class TwoOrbitRig(NamedTuple):
    """The multi-scale rig: poses and which of them are on the far sphere."""

    poses: np.ndarray  # [n, 4, 4] OpenGL camera-to-world
    far: np.ndarray  # [n] bool: True where the view is on the far sphere


def two_orbit_poses(spec: CameraSpec, n: int, far_factor: float, seed: int = 0) -> TwoOrbitRig:
    """The rig's ``n`` viewing directions at two distances: view ``i`` stands ``spec.radius`` from
    the target when ``i`` is even (near sphere) and ``far_factor * spec.radius`` when odd (far
    sphere), so the views split evenly (the near sphere gets the odd one out) and each sphere
    keeps every other direction of the rig, spread as widely as the rig itself.

    Example: ``two_orbit_poses(CameraSpec(radius=3.0), 4, 2.0).poses[:, :3, 3]`` lies at distances
    3, 6, 3, 6 from the target.
    """
    if not far_factor > 1.0:
        raise SceneError(
            f"far_factor must be > 1 (the far sphere outside the near one), got {far_factor}"
        )
    poses = camera_poses(spec, n, seed)
    far = np.arange(n) % 2 == 1
    target = np.asarray(spec.target, np.float64)
    eyes = target + np.where(far, far_factor, 1.0)[:, None] * (poses[:, :3, 3] - target)
    return TwoOrbitRig(np.stack([look_at_opengl(e, target, spec.up) for e in eyes]), far)


def dolly_poses(
    spec: CameraSpec, direction, n: int, from_factor: float, to_factor: float
) -> np.ndarray:
    """``[n, 4, 4]`` the rig's dolly: :func:`pipeline.core.conventions.dolly_line` towards the
    target along ``direction`` (target to camera), from ``from_factor`` to ``to_factor`` times the
    camera radius.

    Example: ``dolly_poses(CameraSpec(radius=2.0), (1, 0, 0), 3, 2.0, 1.0)[:, 0, 3]`` is
    ``[4, 3, 2]`` (target at the origin).
    """
    if n < 2:
        raise SceneError(f"a dolly needs at least 2 frames, got {n}")
    return dolly_line(spec.target, direction, spec.radius, n, from_factor, to_factor, spec.up)


def split_views(n: int, spec: SplitSpec, seed: int = 0) -> dict[str, list[int]]:
    """Disjoint train/val/test index lists covering ``range(n)``.

    Held-out views are spread over the rig (every k-th view after a seeded offset) rather than
    drawn at random, so test views are not clustered on one side. With ``n >= 3`` each split gets
    at least one view when its fraction is non-zero. ``rule="every_8th"``: the hold-out rule of
    :func:`pipeline.core.conventions.holdout_split` instead (the fractions are not used).
    """
    if spec.rule == "every_8th":
        by = {"train": [], "val": [], "test": []}
        for i in range(n):
            by[holdout_split(i, n)].append(i)
        return by
    n_test = int(round(n * spec.test))
    n_val = int(round(n * spec.val))
    if n >= 3:
        n_test = max(n_test, 1 if spec.test > 0 else 0)
        n_val = max(n_val, 1 if spec.val > 0 else 0)
    n_test = min(n_test, max(n - 1, 0))
    n_val = min(n_val, max(n - 1 - n_test, 0))
    rng = np.random.default_rng(seed)
    order = np.arange(n)
    held = n_test + n_val
    if held:
        step = n / held
        offset = rng.uniform(0, step)
        picks = np.unique(np.floor(offset + step * np.arange(held)).astype(int) % n)
        rest = [i for i in order if i not in set(picks)]
        while len(picks) < held:  # collisions after rounding: top up from the rest
            picks = np.append(picks, rest.pop(0))
        picks = rng.permutation(picks)
        test, val = sorted(picks[:n_test].tolist()), sorted(picks[n_test:].tolist())
    else:
        test, val = [], []
    held_set = set(test) | set(val)
    train = [int(i) for i in order if i not in held_set]
    return {"train": train, "val": [int(i) for i in val], "test": [int(i) for i in test]}
