"""Renderer: scale invariance from 1e-3 to 1e4, rays that miss,
and a cross-renderer check with Mitsuba."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerf.components.rays import render_view, view_rays
from nerf.config import MlpFieldConfig, SamplingConfig
from nerf.fields.mlp import FieldOutput, NerfMLP
from nerf.models.vanilla import NerfModel, render_rays
from nerf.types import RayBatch, SceneBox
from pipeline.core import imageio
from pipeline.core.conventions import z_from_ray_t
from tests.helpers import load_transforms, pose_and_cam


def sphere_field(radius=0.5, density=200.0, centre=(0.0, 0.0, 0.0)):
    c = torch.tensor(centre)

    def field(x, d):
        r = torch.linalg.norm(x - c, dim=-1, keepdim=True)
        sigma = torch.where(r < radius, torch.full_like(r, density), torch.zeros_like(r))
        rgb = 0.5 + 0.5 * torch.tanh(x)  # position-coloured
        return FieldOutput(rgb, sigma)

    return field


def grid_rays(eye, n=9, spread=0.3):
    u = torch.linspace(-spread, spread, n)
    dx, dy = torch.meshgrid(u, u, indexing="xy")
    d = torch.stack([dx.flatten(), dy.flatten(), -torch.ones(n * n)], -1)
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    return torch.tensor(eye, dtype=torch.float32).expand(n * n, 3), d


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_scene_scale_invariance(scale):
    cfg = SamplingConfig(n_coarse=64, n_fine=64)
    f = sphere_field()
    ref_o, ref_d = grid_rays((0.0, 0.0, 3.0))
    box1 = SceneBox((-1.0,) * 3, (1.0,) * 3)
    ref = render_rays(f, f, RayBatch(ref_o, ref_d), box1, cfg, torch.ones(3), None, train=False)
    o, d = grid_rays((0.0, 0.0, 3.0 * scale))
    box = SceneBox((-scale,) * 3, (scale,) * 3)
    out = render_rays(f, f, RayBatch(o, d), box, cfg, torch.ones(3), None, train=False)
    torch.testing.assert_close(out.fine.rgb, ref.fine.rgb, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.fine.opacity, ref.fine.opacity, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.fine.depth / scale, ref.fine.depth, atol=1e-4, rtol=1e-4)
    centre = len(o) // 2
    assert ref.fine.depth[centre].item() == pytest.approx(
        2.5, abs=0.02
    )  # the sphere's front at 3 - 0.5
    assert torch.isfinite(out.fine.rgb).all()


def test_rays_missing_the_box_render_background():
    f = sphere_field()
    o = torch.tensor([[5.0, 5.0, 5.0]] * 4)
    d = torch.tensor([[1.0, 0.0, 0.0]] * 4)
    r = render_rays(
        f,
        f,
        RayBatch(o, d),
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        SamplingConfig(),
        torch.tensor([0.2, 0.4, 0.6]),
        None,
        train=True,
    )
    torch.testing.assert_close(r.fine.rgb, torch.tensor([[0.2, 0.4, 0.6]] * 4))
    assert (r.fine.opacity == 0).all()


@pytest.mark.parametrize("hierarchical,expected", [(True, 8 * 2 + 4), (False, 8)])
def test_samples_per_ray_is_a_float(hierarchical, expected):
    """``RenderResult.n_samples`` has one type for both models:
    a float (the fast model's is a mean)."""
    f = sphere_field()
    o, d = grid_rays((0.0, 0.0, 3.0), n=2)
    r = render_rays(
        f,
        f,
        RayBatch(o, d),
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        SamplingConfig(n_coarse=8, n_fine=4, hierarchical=hierarchical),
        torch.ones(3),
        None,
        train=False,
    )
    assert type(r.n_samples) is float and r.n_samples == expected


def test_render_view_renders_a_camera(tiny_sphere):
    """render_view: every pixel's ray of a camera, [h, w] maps back on the CPU."""
    pose, cam, _ = pose_and_cam(tiny_sphere, 0)
    field = sphere_field(radius=0.5, density=1e4)
    model = NerfModel(
        field,
        None,
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        SamplingConfig(n_coarse=64, hierarchical=False),
        (1.0, 1.0, 1.0),
    )
    out = render_view(model, pose, cam, chunk=100)
    assert out["rgb"].shape == (cam.h, cam.w, 3) and out["opacity"].shape == out["depth"].shape == (
        cam.h,
        cam.w,
    )
    o, d = view_rays(pose, cam)  # the loader's rays of the same camera
    ref = render_rays(
        field,
        None,
        RayBatch(o.reshape(-1, 3), d.reshape(-1, 3)),
        model.box,
        model.sampling,
        model.background,
        None,
        train=False,
    )
    torch.testing.assert_close(out["rgb"], ref.fine.rgb.reshape(cam.h, cam.w, 3))
    torch.testing.assert_close(out["depth"], ref.fine.depth.reshape(cam.h, cam.w))


def test_gradients_flow_through_hierarchical_rendering():
    m = NerfMLP(MlpFieldConfig(depth=2, width=16))
    o, d = grid_rays((0.0, 0.0, 3.0), n=4)
    g = torch.Generator()
    g.manual_seed(0)
    r = render_rays(
        m,
        m,
        RayBatch(o, d),
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        SamplingConfig(n_coarse=8, n_fine=8),
        torch.ones(3),
        g,
        train=True,
    )
    (r.fine.rgb.sum() + r.coarse.rgb.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_analytic_sphere_matches_mitsuba_silhouette_and_depth(tiny_sphere):
    """A NeRF field holding the unit sphere renders synth's mask and depth of the sphere mesh."""
    t = load_transforms(tiny_sphere)
    lo, hi = t["aabb"]
    box = SceneBox(tuple(lo), tuple(hi)).padded(0.05)
    # The field works in the normalised box; the unit sphere there has radius 1 / scale.
    field = sphere_field(radius=1.0 / box.scale, density=1e4)
    cfg = SamplingConfig(n_coarse=128, n_fine=128)
    for k in range(3):
        pose, cam, fr = pose_and_cam(tiny_sphere, k)
        o, d = view_rays(pose, cam)
        r = render_rays(
            field,
            field,
            RayBatch(o.reshape(-1, 3), d.reshape(-1, 3)),
            box,
            cfg,
            torch.ones(3),
            None,
            train=False,
        )
        acc = r.fine.opacity.reshape(cam.h, cam.w).numpy()
        z = z_from_ray_t(r.fine.depth.reshape(cam.h, cam.w).numpy(), cam)
        mask = imageio.read_image(tiny_sphere / fr["mask_path"])[..., 0] > 0.5
        z_true = np.load(tiny_sphere / fr["depth_npy_path"])
        assert ((acc > 0.5) == mask).mean() > 0.98
        both = mask & (acc > 0.99)
        assert np.abs(z[both] - z_true[both]).max() < 0.03  # sample spacing and tessellation
        assert np.median(np.abs(z[both] - z_true[both])) < 0.01
