"""Sparse depth of a real COLMAP run against synth's depth maps: the rays end on the surface."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nerf.data.loader import load_dataset
from nerf.data.sparse_depth import sparse_depth
from pipeline.core.sim3 import umeyama


@pytest.fixture(scope="module")
def posed(sfm_default, tmp_path_factory) -> Path:
    from pipeline.pose import PoseConfig, run_pose

    out = tmp_path_factory.mktemp("sparse_depth") / "pose"
    run_pose(sfm_default, out, PoseConfig(mapper="global"))
    return out


@pytest.mark.slow  # a real COLMAP run
def test_sfm_points_lie_on_the_rendered_surface(sfm_default, posed):
    data = load_dataset(posed, splits=("train",))
    sd, why = sparse_depth(data)
    assert sd is not None, why
    truth = json.loads((sfm_default / "transforms.json").read_text())
    by_name = {Path(f["file_path"]).stem: f for f in truth["frames"]}
    views = data.splits["train"]
    frames = [by_name[Path(n).stem] for n in views.names]
    true_poses = np.array([f["transform_matrix"] for f in frames])  # [n, 4, 4] OpenGL
    to_truth = umeyama(views.poses[:, :3, 3], true_poses[:, :3, 3])
    ends = to_truth.apply(sd.origins + sd.depth[:, None] * sd.dirs)  # [m, 3] truth frame
    rel = []
    for k, end in enumerate(ends):
        c2w = true_poses[sd.view[k]]
        p = (end - c2w[:3, 3]) @ c2w[:3, :3]  # camera axes, OpenGL: -Z forward
        z = -p[2]
        u = truth["fl_x"] * p[0] / z + truth["cx"]
        v = -truth["fl_y"] * p[1] / z + truth["cy"]
        depth = np.load(sfm_default / frames[sd.view[k]]["depth_npy_path"])  # [h, w] z-depth
        i, j = int(v), int(u)
        if 0 <= i < depth.shape[0] and 0 <= j < depth.shape[1] and np.isfinite(depth[i, j]):
            rel.append(abs(z - depth[i, j]) / depth[i, j])
    rel = np.array(rel)
    assert len(rel) > 0.9 * len(sd)
    # SIFT points sit on texture, some at silhouettes where the next pixel is background
    assert np.median(rel) < 0.005 and np.mean(rel < 0.05) > 0.9
