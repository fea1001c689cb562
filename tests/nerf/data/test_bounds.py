"""Bounds from the images: the visual hull never cuts what the silhouettes show;
the frustum fallback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nerf.data import bounds as B
from nerf.data.loader import Views, has_silhouettes, load_dataset, scene_box
from pipeline.core.conventions import Pinhole, look_at_opengl, pixel_rays_opengl
from synth.dataset import RenderConfig, synthesize
from synth.scene import BUILTIN_SCENES
from tests.helpers import to_blender_layout


def fibonacci_cameras(n: int, radius: float, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], -1)
    return np.stack([look_at_opengl(np.asarray(target) + radius * d, target) for d in dirs])


def sphere_silhouettes(poses, cam, centre, r) -> np.ndarray:
    """Exact coverage (pixel-centre ray hits the sphere) ``[n, h, w]``."""
    out = []
    for pose in poses:
        rays = pixel_rays_opengl(pose, cam)
        oc = rays.origins - centre
        b = np.sum(oc * rays.directions, -1)
        disc = b**2 - (np.sum(oc**2, -1) - r**2)
        out.append(((disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0)) > 0)).astype(np.float32))
    return np.stack(out)


def silhouette_views(alphas, poses, cam) -> Views:
    """Views ``v0 v1 ...`` of black images with the silhouettes ``alphas`` ``[n, h, w]``, seen from
    ``poses`` through ``cam``."""
    n = len(alphas)
    return Views(
        [f"v{i}" for i in range(n)],
        np.zeros((*alphas.shape, 3), np.float32),
        alphas,
        poses,
        [cam] * n,
    )


@pytest.mark.parametrize("radius, fov", [(4.0, 40.0), (2.2, 60.0)])
def test_visual_hull_of_a_sphere_contains_it_and_is_tight(radius, fov):
    centre, r = np.array([0.3, -0.2, 0.1]), 0.8
    poses = fibonacci_cameras(24, radius, centre)
    cam = Pinhole.from_fov_x(64, 64, fov)
    alphas = sphere_silhouettes(poses, cam, centre, r)
    carved = B.visual_hull(B.search_box(poses, 2 * radius), alphas, poses, [cam] * len(poses))
    assert np.all(carved.box.lo <= centre - r) and np.all(carved.box.hi >= centre + r)
    assert carved.box.side <= 1.3 * 2 * r
    # no cell whose centre lies in the sphere is carved away
    centres, _ = B.cell_centres(carved.grid_box, carved.occupied.shape[0])
    inside = np.linalg.norm(centres - centre, axis=1) < r
    assert carved.occupied.reshape(-1)[inside].all()


def test_silhouettes_that_do_not_agree_carve_everything_and_say_so():
    poses = fibonacci_cameras(12, 4.0)
    cam = Pinhole.from_fov_x(32, 32, 40.0)
    alphas = np.zeros((12, 32, 32), np.float32)
    alphas[:6, 14:18, 14:18] = 1.0  # half the views see something, the others see nothing there
    assert B.visual_hull(B.search_box(poses, 8.0), alphas, poses, [cam] * 12).box is None


def test_summed_area_counts_rectangles():
    m = np.random.default_rng(0).random((7, 9)) > 0.5
    sat = B.summed_area(m)
    assert (
        sat[7, 9] == m.sum() and sat[3, 4] - sat[1, 4] - sat[3, 2] + sat[1, 2] == m[1:3, 2:4].sum()
    )


def test_common_frustum_holds_what_every_camera_looks_at():
    poses = fibonacci_cameras(16, 4.0)
    cam = Pinhole.from_fov_x(32, 32, 40.0)
    box = B.common_frustum(B.search_box(poses, 8.0), poses, [cam] * 16)
    half_view = 4.0 * np.tan(np.radians(20.0))  # the frame's half-width at the target
    assert np.all(box.lo < 0) and np.all(box.hi > 0)
    assert box.side < 2 * 4.0 and box.side > half_view


def test_visible_background_has_no_silhouettes():
    opaque = np.ones((4, 8, 8), np.float32)
    cut = opaque.copy()
    cut[:, :2] = 0.0
    assert not has_silhouettes(opaque) and not has_silhouettes(None) and has_silhouettes(cut)


FAST_SCENES = ("default", "env_visible")  # one with silhouettes, one with a visible background


@pytest.mark.parametrize(
    "scene",
    [
        s if s in FAST_SCENES else pytest.param(s, marks=pytest.mark.slow)
        for s in sorted(BUILTIN_SCENES)
    ],
)
def test_carved_box_of_every_builtin_scene_contains_the_truth(scene, tmp_path):
    """Never cut away what the images show (the tightness target, 1.3x the true side,
    is a benchmark at 200x200)."""
    full = tmp_path / "full"
    synthesize(
        scene, full, RenderConfig(res=48, views=40, spp=2, seed=0)
    )  # the default rig of 40 views
    meta = json.loads((full / "meta.json").read_text())
    lo, hi = np.array(meta["aabb"][0]), np.array(meta["aabb"][1])
    data = load_dataset(to_blender_layout(full, tmp_path / "blender"))
    box_lo, box_hi = np.array(data.box.lo), np.array(data.box.hi)
    assert np.all(box_lo <= lo) and np.all(box_hi >= hi), (data.box_source, data.box, lo, hi)
    assert data.box_source == ("frustum" if meta["background"]["visible"] else "visual_hull")
    assert np.max(box_hi - box_lo) < 0.75 * np.max(
        np.ptp(data.splits["train"].poses[:, :3, 3], axis=0)
    )


def test_an_object_that_leaves_most_frames_is_not_carved(tmp_path):
    """Close cameras crop the sphere in every view: the loader keeps the conservative cube."""
    centre, r = np.zeros(3), 1.0
    poses = fibonacci_cameras(16, 2.6)  # angular radius 22.6 deg > 20 deg half field of view
    cam = Pinhole.from_fov_x(48, 48, 40.0)
    alphas = sphere_silhouettes(poses, cam, centre, r)
    assert B.leaves_frame(alphas).all()
    views = silhouette_views(alphas, poses, cam)
    choice = scene_box({}, {}, "blender", views, 0.05)
    assert choice.source == "cameras" and "leaves the frame" in choice.reason
    assert np.all(np.array(choice.box.lo) <= -r) and np.all(np.array(choice.box.hi) >= r)


def _rotated(pose: np.ndarray, deg: float, axis) -> np.ndarray:
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx
    out = pose.copy()
    out[:3, :3] = r @ pose[:3, :3]
    return out


def test_recovered_poses_carve_with_slack_and_keep_the_object():
    """Silhouettes rendered with the true cameras, carved with cameras 2 degrees off (the pose stage
    still calls that correct): without the slack this carves the sphere's bottom away."""
    centre, r = np.zeros(3), 0.9
    true = fibonacci_cameras(24, 4.0)
    cam = Pinhole.from_fov_x(128, 128, 40.0)
    alphas = sphere_silhouettes(true, cam, centre, r)
    rng = np.random.default_rng(0)
    off = np.stack([_rotated(p, 2.0, rng.normal(size=3)) for p in true])
    views = silhouette_views(alphas, off, cam)
    choice = scene_box(
        {"aabb": [[-3.0] * 3, [3.0] * 3], "aabb_source": "sfm_points"}, {}, "nerfstudio", views, 0.0
    )
    assert choice.source == "visual_hull" and "recovered poses" in choice.reason
    assert np.all(np.array(choice.box.lo) <= centre - r) and np.all(
        np.array(choice.box.hi) >= centre + r
    )
