"""Pixel footprints: cone radii, multi-scale splits, the training pool, level weights, the rule."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nerf import config as C
from nerf.adaptive.rules import FOOTPRINT_SPAN, footprint, footprint_span
from nerf.components.encodings import level_weights
from nerf.components.rays import RADIUS_PER_SPACING, pixel_radii
from nerf.data.loader import load_dataset, scale_groups
from nerf.engine.raypool import build_pool
from nerf.export.camera_paths import DOLLY_FROM, DOLLY_TO, dolly_poses
from nerf.fields.hashgrid import FastField
from pipeline.core.conventions import Pinhole, look_at_opengl
from pipeline.core.errors import DatasetError
from tests.helpers import SMALL_FAST, to_mipnerf_multiscale


@pytest.fixture(scope="module")
def multiscale(tiny_sphere, tmp_path_factory):
    return to_mipnerf_multiscale(tiny_sphere, tmp_path_factory.mktemp("ms") / "sphere")


def test_pixel_radius_at_the_centre_is_the_spacing_times_two_over_root_12():
    cam = Pinhole(200.0, 200.0, 50.0, 50.0, 100, 100)
    r = pixel_radii(cam)
    assert r.shape == (100, 100)
    assert r[50, 50] == pytest.approx(RADIUS_PER_SPACING / 200.0, rel=1e-3)
    assert r[0, 0] < r[50, 50]  # off-axis pixels subtend less on the unit sphere


def test_pixel_radius_doubles_when_the_image_is_halved():
    cam = Pinhole(80.0, 80.0, 32.0, 32.0, 64, 64)
    assert pixel_radii(cam.downscaled(2))[16, 16] == pytest.approx(
        2 * pixel_radii(cam)[32, 32], rel=2e-3
    )


def test_scale_groups_from_lossmult_or_scale():
    frames = [{"file_path": "a", "lossmult": 1.0}, {"file_path": "b", "lossmult": 16.0}]
    groups = scale_groups(frames, "x")
    assert [(s, m) for s, m, _ in groups] == [(1.0, 1.0), (4.0, 16.0)]
    frames = [{"file_path": "a", "scale": 2}, {"file_path": "b", "scale": 4}]
    assert [(s, m) for s, m, _ in scale_groups(frames, "x")] == [(1.0, 1.0), (2.0, 4.0)]
    assert len(scale_groups([{"file_path": "a"}, {"file_path": "b"}], "x")) == 1


@pytest.mark.parametrize("bad", [0, -4, "big", float("nan"), None])
def test_scale_groups_refuse_a_lossmult_that_is_not_a_positive_number(bad):
    with pytest.raises(DatasetError, match="r_7.*lossmult must be a positive number"):
        scale_groups([{"file_path": "r_7", "lossmult": bad}], "transforms_train.json")


def test_mipnerf_multiscale_layout_loads_one_group_per_scale(multiscale):
    data = load_dataset(multiscale)
    groups = data.at_all_scales("train")
    assert [g.scale for g in groups] == [1.0, 2.0, 4.0, 8.0]
    assert [g.lossmult for g in groups] == [1.0, 4.0, 16.0, 64.0]
    assert [g.images.shape[1] for g in groups] == [32, 16, 8, 4]
    assert len({len(g) for g in groups}) == 1
    for g in groups[1:]:
        assert g.cams[0].fl_x == pytest.approx(groups[0].cams[0].fl_x / g.scale)
        np.testing.assert_allclose(g.poses, groups[0].poses)
    # the 1/2 image is the box filter of the full one (as written)
    full = groups[0].images[0]
    half = full.reshape(16, 2, 16, 2, 3).mean((1, 3))
    assert np.abs(groups[1].images[0] - half).mean() < 0.02


def test_pool_draws_every_scale_equally_and_one_group_as_randint(multiscale, tiny_sphere):
    pool = build_pool(load_dataset(multiscale).at_all_scales("train"))
    assert pool.sizes[0] == 4 * pool.sizes[1] == 16 * pool.sizes[2]
    g = torch.Generator().manual_seed(0)
    idx = pool.draw(40000, g).numpy()
    assert idx.min() >= 0 and idx.max() < sum(pool.sizes)
    counts = np.histogram(idx, np.cumsum((0,) + pool.sizes))[0]
    np.testing.assert_allclose(counts / 40000, 0.25, atol=0.015)
    assert pool.radii[-1] > 7 * pool.radii[0]
    single = build_pool(load_dataset(tiny_sphere).at_all_scales("train"))
    a = single.draw(64, torch.Generator().manual_seed(3))
    b = torch.randint(0, single.sizes[0], (64,), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_level_weights_closed_forms():
    w = level_weights(torch.tensor([0.0, 2 / 16, 20 / 16]), [16, 32])
    # footprint of 0, 1 and 10 cells at level 0; twice that at level 1
    np.testing.assert_allclose(
        w.numpy(),
        [
            [1.0, 1.0],
            [math.erf(1 / math.sqrt(8)), math.erf(1 / math.sqrt(32))],
            [math.erf(0.1 / math.sqrt(8)), math.erf(0.05 / math.sqrt(8))],
        ],
        rtol=1e-5,
    )
    assert torch.isfinite(level_weights(torch.tensor([1e30, 1e-30]), [16, 4096])).all()


def test_fast_field_footprint_zero_is_a_point_and_huge_silences_every_level():
    torch.manual_seed(0)
    cfg = C.HashGridFieldConfig(levels=4, log2_table_size=10, hidden_width=16, footprint="on")
    field = FastField(cfg, use_kernel=False)
    with torch.no_grad():
        field.grid.table.normal_()
    x = torch.rand(32, 3) * 2 - 1
    assert torch.equal(field.trunk(x), field.trunk(x, torch.zeros(32)))
    blurred = field.trunk(x, torch.full((32,), 1e6))
    no_features = field.density_net(torch.zeros(32, field.grid.n_out))
    torch.testing.assert_close(blurred, no_features, atol=1e-5, rtol=0)
    assert not torch.allclose(field.trunk(x), blurred)


def test_footprint_rule_on_for_several_scales_off_for_one(multiscale, tiny_sphere):
    cfg = C.replace(SMALL_FAST, field={"footprint": "auto"})
    ms = load_dataset(multiscale)
    assert footprint_span(ms) > FOOTPRINT_SPAN
    on, why = footprint(cfg, ms)
    assert on and "4 scales" in why
    one = load_dataset(tiny_sphere)
    assert footprint_span(one) < 1.5  # one distance: only the box shape spreads them
    assert footprint(cfg, one)[0] is False
    assert footprint(C.replace(cfg, field={"footprint": "off"}), ms)[0] is False


def test_dolly_moves_from_far_to_near_looking_at_the_centre():
    eyes = [(3 * math.cos(a), 3 * math.sin(a), 1.0) for a in np.linspace(0, 6, 8)]
    poses = np.stack([look_at_opengl(e, (0, 0, 0)) for e in eyes])
    path = dolly_poses(poses, np.zeros(3), 5)
    d = np.linalg.norm(path[:, :3, 3], axis=1)
    np.testing.assert_allclose(d[[0, -1]], np.array([DOLLY_FROM, DOLLY_TO]) * math.sqrt(10))
    assert np.all(np.diff(d) < 0)
    forward = -path[:, :3, 2]
    np.testing.assert_allclose(forward, -path[:, :3, 3] / d[:, None], atol=1e-9)


def test_training_and_eval_on_a_multiscale_split(multiscale, tmp_path):
    from nerf.trainer import train
    from pipeline.eval.score import evaluate_run

    cfg = C.replace(SMALL_FAST, train={"iters": 3})
    train(cfg, multiscale, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert {d["name"]: d["value"] for d in meta["decisions"]}["footprint"] is True
    s = evaluate_run(tmp_path / "run")["summary"]
    assert [g["scale"] for g in s["by_scale"]] == [1.0, 2.0, 4.0, 8.0]
    assert s["psnr_scales_mean"] == pytest.approx(np.mean([g["psnr"] for g in s["by_scale"]]))
    assert s["psnr"] == s["by_scale"][0]["psnr"]
    assert all(math.isfinite(g["ssim"]) for g in s["by_scale"])


def test_rendering_in_chunks_passes_each_chunk_its_own_radii():
    from nerf.components.rays import render_image_rays
    from nerf.models.fast import FastModel
    from nerf.types import SceneBox

    torch.manual_seed(0)
    cfg = C.HashGridFieldConfig(levels=4, log2_table_size=10, hidden_width=16, footprint="on")
    model = FastModel(cfg, C.SamplingConfig(march_steps=32), SceneBox((-1,) * 3, (1,) * 3), None)
    with torch.no_grad():
        model.field.grid.table.normal_()
    model.eval()
    o = torch.tensor([0.0, 0.0, 3.0]).expand(4, 5, 3).contiguous()
    d = torch.nn.functional.normalize(
        torch.rand(4, 5, 3) * 0.2 - torch.tensor([0.1, 0.1, 1.0]), dim=-1
    )
    radii = torch.linspace(0.0, 0.05, 20).reshape(4, 5)
    whole = render_image_rays(model, o, d, 64, radii=radii)["rgb"]
    chunked = render_image_rays(model, o, d, 3, radii=radii)["rgb"]
    torch.testing.assert_close(chunked, whole)
    assert not torch.allclose(render_image_rays(model, o, d, 64)["rgb"], whole)


def test_footprint_span_reads_the_distance_to_the_centre_not_to_the_box_edge(tiny_sphere):
    import dataclasses

    from nerf.types import SceneBox

    data = load_dataset(tiny_sphere)
    r = float(np.median(np.linalg.norm(data.splits["train"].poses[:, :3, 3], axis=1)))
    # a box whose faces nearly reach the cameras (a capture's SfM box): the distances to its
    # nearest points spread widely, the distances to what the cameras look at do not
    wide = dataclasses.replace(data, box=SceneBox((-0.9 * r,) * 3, (0.9 * r,) * 3))
    assert footprint_span(wide) < 1.2
    assert footprint(C.replace(SMALL_FAST, field={"footprint": "auto"}), wide)[0] is False


def test_the_dolly_is_a_split_of_the_loader_inside_the_dataset_root(multiscale, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(multiscale, root)
    test = json.loads((root / "transforms_test.json").read_text())
    frames = [f for f in test["frames"] if f["lossmult"] == 1.0]
    (root / "transforms_dolly.json").write_text(json.dumps({**test, "frames": frames}))
    views = load_dataset(root, splits=("dolly",)).splits["dolly"]
    assert len(views) == len(frames) and views.images.shape[1] == 32
    bad = [{**frames[0], "file_path": "../outside"}]
    (root / "transforms_dolly.json").write_text(json.dumps({**test, "frames": bad}))
    with pytest.raises(DatasetError, match=r"transforms_dolly.json: frame 0 .*outside"):
        load_dataset(root, splits=("dolly",))
