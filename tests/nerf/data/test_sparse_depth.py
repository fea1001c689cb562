"""Sparse depth from a dataset's SfM model: exact distances in the dataset's frame, models of other
cameras refused, uncertain points left out, and the training term decided from the data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nerf import config as C
from nerf.components.rays import pixel_radii
from nerf.components.volume import sparse_depth_loss_packed
from nerf.data.common_size import ROLL
from nerf.data.loader import load_dataset
from nerf.data.sparse_depth import MAX_ERROR_PX, STD_PER_PIXEL, model_frame, sparse_depth
from nerf.engine.raypool import build_depth_pool
from nerf.trainer import train
from pipeline.core.colmap_io import ColmapCamera, ColmapImage, ColmapModel, qvec_from_rotation
from pipeline.core.conventions import look_at_opengl
from pipeline.core.errors import ConfigError
from pipeline.core.imageio import write_png
from pipeline.core.sim3 import Sim3
from tests.helpers import random_rotation, write_colmap_model

W = H = 16
FOCAL = 20.0
N_VIEWS = 8
# the dataset's world from COLMAP's: a rotation, a scale and a shift that no one undoes
TO_DATASET = Sim3(0.37, random_rotation(np.random.default_rng(5)), np.array([0.4, -1.2, 2.0]))


def _colmap_image(iid: int, world_from_cam_gl: np.ndarray, name: str) -> ColmapImage:
    cv = world_from_cam_gl @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV axes
    r = cv[:3, :3].T
    return ColmapImage(iid, qvec_from_rotation(r), -r @ cv[:3, 3], 1, name)


def make_capture(
    root: Path,
    errors: list[float] | None = None,
    model_shift: float = 0.0,
    model: bool = True,
    alpha: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A transforms.json dataset of ``N_VIEWS`` cameras around random points, with the COLMAP model
    of the same cameras in another frame (``model_shift``: one camera moved, in units of the
    spread) under ``colmap/sparse/0``; the points and the poses, in the dataset's frame."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (12, 3))
    angles = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    eyes = [[3 * np.cos(a), 3 * np.sin(a), 1.0] for a in angles]
    poses = np.stack([look_at_opengl(eye, [0, 0, 0]) for eye in eyes])
    (root / "images").mkdir(parents=True)
    frames = []
    for i, pose in enumerate(poses):
        img = rng.uniform(0, 1, (H, W, 4 if alpha else 3))
        if alpha:  # an object in the middle against transparency
            img[..., 3] = 0.0
            img[4:12, 4:12, 3] = 1.0
        write_png(root / "images" / f"v{i}.png", img)
        frames.append({"file_path": f"images/v{i}.png", "transform_matrix": pose.tolist()})
    meta = {"fl_x": FOCAL, "fl_y": FOCAL, "cx": W / 2, "cy": H / 2, "w": W, "h": H}
    meta.update(
        frames=frames,
        train_filenames=[f["file_path"] for f in frames],
        val_filenames=[],
        test_filenames=[],
    )
    (root / "transforms.json").write_text(json.dumps(meta))
    if model:
        back = TO_DATASET.inverse()
        in_colmap = back.apply_pose(poses)
        in_colmap[0, :3, 3] += model_shift * 3.0
        images = {i + 1: _colmap_image(i + 1, p, f"v{i}.jpg") for i, p in enumerate(in_colmap)}
        cam = ColmapCamera(1, "PINHOLE", W, H, (FOCAL, FOCAL, W / 2, H / 2))
        colmap = ColmapModel({1: cam}, images, back.apply(pts), np.zeros((len(pts), 3), np.uint8))
        tracks = [list(images) for _ in pts]
        write_colmap_model(colmap, root / "colmap" / "sparse" / "0", "bin", tracks, errors)
    return pts, poses


def test_each_observation_ends_at_its_point_in_the_datasets_frame(tmp_path):
    pts, poses = make_capture(tmp_path / "d")
    data = load_dataset(tmp_path / "d", splits=("train",))
    sd, why = sparse_depth(data)
    assert sd is not None, why
    assert len(sd) == len(pts) * N_VIEWS and sd.n_points == len(pts)
    assert "96 observations of 12 SfM points" in why and "colmap/sparse/0" in why
    order = np.argsort(data.splits["train"].names)
    eyes = data.splits["train"].poses[:, :3, 3]
    np.testing.assert_allclose(eyes[order], poses[:, :3, 3], atol=1e-9)
    ends = sd.origins + sd.depth[:, None] * sd.dirs  # [m, 3] where each ray is told to end
    gap = np.linalg.norm(ends[:, None, :] - pts[None], axis=2).min(axis=1)
    assert gap.max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(sd.dirs, axis=1), 1.0, atol=1e-6)
    # errors of 0 px count as half a pixel
    np.testing.assert_allclose(sd.std, sd.depth * 0.5 / FOCAL * STD_PER_PIXEL, rtol=1e-5)


def test_the_pool_draws_only_the_rays_it_keeps(tmp_path):
    make_capture(tmp_path / "d")
    data = load_dataset(tmp_path / "d", splits=("train",))
    sd, _ = sparse_depth(data)
    views = data.splits["train"]
    whole = build_depth_pool(sd, views)
    assert len(whole.depth) == len(sd) and whole.radii is not None
    radius = float(np.median(pixel_radii(views.cams[0])))
    np.testing.assert_allclose(whole.radii.numpy(), radius, rtol=1e-6)  # one camera
    keep = sd.view != 3  # the rays of every view but one, as points
    part = build_depth_pool(sd, keep=keep)
    assert part.radii is None and len(part.depth) == int(keep.sum())
    b = part.batch(500, torch.Generator().manual_seed(0))
    assert b.radii is None and b.depth.shape == (500,)
    kept = {(tuple(o), t) for o, t in zip(sd.origins[keep].tolist(), sd.depth[keep].tolist())}
    drawn = zip(b.origins.tolist(), b.depth.tolist())
    assert all((tuple(o), t) in kept for o, t in drawn)  # whole rays, none of view 3
    assert build_depth_pool(sd, keep=np.zeros(len(sd), bool)) is None


def test_a_model_of_other_cameras_gives_no_depth(tmp_path):
    make_capture(tmp_path / "d", model_shift=0.05)
    sd, why = sparse_depth(load_dataset(tmp_path / "d", splits=("train",)))
    assert sd is None
    assert "is not the dataset's cameras" in why and "camera centres" in why


def test_uncertain_points_are_left_out(tmp_path):
    errors = [0.3] * 10 + [MAX_ERROR_PX * 2] * 2
    make_capture(tmp_path / "d", errors=errors)
    sd, _ = sparse_depth(load_dataset(tmp_path / "d", splits=("train",)))
    assert sd is not None and sd.n_points == 10


def test_a_dataset_without_a_model_has_no_depth(tmp_path):
    make_capture(tmp_path / "d", model=False)
    sd, why = sparse_depth(load_dataset(tmp_path / "d", splits=("train",)))
    assert sd is None and why == "no SfM model beside the dataset"


def test_the_loss_is_least_when_the_weight_sits_at_the_depth():
    t = torch.linspace(0.0, 2.0, 21)  # [21] samples of one ray
    ids = torch.zeros(21, dtype=torch.long)
    depth, std = torch.ones(1), torch.full((1,), 0.1)

    def loss_with_weight_at(k: int, mass: float = 1.0) -> float:
        w = torch.zeros(21)
        w[k] = mass
        return float(sparse_depth_loss_packed(w, t, ids, depth, std)[0])

    at = loss_with_weight_at(10)
    assert at == pytest.approx(-np.log(1.01))
    assert at < loss_with_weight_at(9) < loss_with_weight_at(6)
    assert loss_with_weight_at(10, 0.5) > at  # half the ray passing through is no surface
    assert loss_with_weight_at(0, 0.0) == pytest.approx(-np.log(0.01))  # finite without weight


def _tiny_fast(more: dict | None = None) -> C.RunConfig:
    train_cfg = {"iters": 3, "val_every": 0, "ckpt_every": 0, **(more or {})}
    return C.replace(C.get_preset("fast"), train=train_cfg)


def test_training_uses_the_depth_where_the_model_matches(tmp_path):
    make_capture(tmp_path / "d")
    train(_tiny_fast(), tmp_path / "d", tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    d = next(d for d in meta["decisions"] if d["name"] == "sparse_depth")
    assert d["value"] is True and "96 observations" in d["reason"]
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["train"]["sparse_depth"] == "on"


def test_training_without_a_model_says_why_and_on_is_refused(tmp_path):
    make_capture(tmp_path / "d", model=False)
    train(_tiny_fast(), tmp_path / "d", tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    d = next(d for d in meta["decisions"] if d["name"] == "sparse_depth")
    assert d["value"] is False and d["reason"] == "no SfM model beside the dataset"
    with pytest.raises(ConfigError, match="sparse_depth is on, but no SfM model"):
        train(_tiny_fast({"sparse_depth": "on"}), tmp_path / "d", tmp_path / "run2")


def test_an_object_against_transparency_trains_without_it(tmp_path):
    make_capture(tmp_path / "d", alpha=True)
    train(_tiny_fast(), tmp_path / "d", tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    d = next(d for d in meta["decisions"] if d["name"] == "sparse_depth")
    assert d["value"] is False and "silhouettes" in d["reason"]


def _ring_poses(n: int = 8) -> np.ndarray:
    """``[n, 4, 4]`` OpenGL cameras on a ring, looking at the origin."""
    return np.stack(
        [
            look_at_opengl(np.array([3 * np.cos(a), 3 * np.sin(a), 0.5 + 0.1 * k]), np.zeros(3))
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))
        ]
    )


def test_the_models_frame_ignores_the_roll_of_a_turned_view_not_a_tilted_one():
    rng = np.random.default_rng(3)
    ours = _ring_poses()
    sim = Sim3(2.5, random_rotation(rng), np.array([0.3, -1.0, 0.2]))
    colmap = sim.inverse().apply_pose(ours)  # the same cameras in another world frame
    turned = ours.copy()
    turned[2] = ours[2] @ ROLL  # the loader turned view 2 by a quarter to the common size
    fit, why = model_frame(colmap, turned)
    assert fit is not None and why == ""
    np.testing.assert_allclose(fit.apply(colmap[:, :3, 3]), ours[:, :3, 3], atol=1e-9)
    tilted = ours.copy()
    c, s = np.cos(np.radians(2)), np.sin(np.radians(2))
    tilted[5, :3, :3] = ours[5, :3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    fit, why = model_frame(colmap, tilted)  # view 5 looks 2 degrees elsewhere: another camera
    assert fit is None and why.startswith("optical axes 2 deg apart")
