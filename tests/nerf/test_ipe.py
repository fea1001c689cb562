"""mip-NeRF's integrated positional encoding: the frustum Gaussian against its integrals and a
Monte-Carlo estimate, IPE against PE, the paper model and training with ``encoding="ipe"``."""

from __future__ import annotations

import argparse
import json
import math

import pytest
import torch

from nerf import config as C
from nerf.components.frustum import conical_frustum_gaussian, frustum_shape_ratio
from nerf.engine.step import train_step
from nerf.fields.mlp import NerfMLP, integrated_positional_encoding, positional_encoding
from nerf.models.registry import make_model
from nerf.models.vanilla import NerfModel
from nerf.trainer import train
from nerf.types import RayBatch, SceneBox
from pipeline.commands import train as cli
from pipeline.core.errors import ConfigError
from tests.helpers import tiny_mlp

SMALL = C.MlpFieldConfig(depth=2, width=32, skips=(1,), color_width=16, pos_freqs=6, dir_freqs=2)


def unit(v) -> torch.Tensor:
    d = torch.tensor(v, dtype=torch.float64)
    return d / torch.linalg.norm(d)


def frustum_points(d, t0, t1, r, n, seed=0) -> torch.Tensor:
    """``[n, 3]`` points uniform in the volume of the cone's frustum ``t0 <= t <= t1`` (float64):
    ``t`` with density ``~ t^2`` (inverse CDF), then uniform in the disc of radius ``r t``."""
    g = torch.Generator().manual_seed(seed)
    u, v, w = torch.rand(3, n, generator=g, dtype=torch.float64)
    t = (t0**3 + u * (t1**3 - t0**3)) ** (1 / 3)  # [n]
    rho, phi = r * t * v.sqrt(), 2 * math.pi * w  # [n]
    e1 = torch.linalg.cross(d, torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64))
    e1 = e1 / torch.linalg.norm(e1)
    e2 = torch.linalg.cross(d, e1)
    return t[:, None] * d + rho[:, None] * (phi.cos()[:, None] * e1 + phi.sin()[:, None] * e2)


def reference_moments(d, t0, t1, r):
    """Mean and covariance diagonal of the frustum straight from its integrals (float64):
    ``E[t^k] = 3 (t1^(k+3) - t0^(k+3)) / ((k + 3) (t1^3 - t0^3))``, per-axis disc variance
    ``(r t)^2 / 4``."""
    t0, t1, d = (torch.as_tensor(a, dtype=torch.float64) for a in (t0, t1, d))
    m = lambda k: 3 * (t1 ** (k + 3) - t0 ** (k + 3)) / ((k + 3) * (t1**3 - t0**3))  # noqa: E731
    t_var = m(2) - m(1) ** 2
    r_var = r**2 * m(2) / 4
    return m(1) * d, t_var * d * d + r_var * (1 - d * d)


# (t0, t1, r): a thin and a wide frustum, one from the apex, a wide cone
CASES = [(2.0, 2.2, 0.05), (1.0, 3.0, 0.1), (0.0, 1.0, 0.2), (0.5, 0.8, 0.6)]


@pytest.mark.parametrize("t0,t1,r", CASES)
def test_frustum_gaussian_matches_a_monte_carlo_estimate(t0, t1, r):
    d = unit([0.2, -0.4, 0.9])
    x = frustum_points(d, t0, t1, r, 8000)  # [n, 3]
    g = conical_frustum_gaussian(d, torch.tensor(t0).double(), torch.tensor(t1).double(), r)
    sd = x.var(0).sqrt()  # [3]
    torch.testing.assert_close(g.mean, x.mean(0), atol=float(0.05 * sd.max()), rtol=0)
    torch.testing.assert_close(g.var, x.var(0), rtol=0.05, atol=0)


@pytest.mark.parametrize("t0,t1,r", CASES)
@pytest.mark.parametrize("scale", [1e-12, 1e-6, 1.0, 1e6, 1e18])
def test_float32_frustum_gaussian_equals_the_float64_integrals_at_every_scale(t0, t1, r, scale):
    d = unit([0.6, 0.0, -0.8]).float()
    a, b = torch.tensor(t0 * scale), torch.tensor(t1 * scale)  # float32
    g = conical_frustum_gaussian(d, a, b, torch.tensor(r))
    mean, var = reference_moments(d.double(), a.double(), b.double(), r)
    assert torch.isfinite(g.mean).all() and torch.isfinite(g.var).all()
    torch.testing.assert_close(g.mean.double(), mean, rtol=1e-5, atol=0)
    torch.testing.assert_close(g.var.double(), var, rtol=1e-4, atol=0)


@pytest.mark.parametrize("t", [1e-12, 1e-3, 1.0, 1e4])
def test_a_zero_width_frustum_is_the_disc_of_its_radius(t):
    d = unit([0.0, 0.6, 0.8]).float()
    r = 0.01
    g = conical_frustum_gaussian(d, torch.tensor(t), torch.tensor(t), torch.tensor(r))
    disc = (r * t) ** 2 / 4  # per perpendicular axis; 0 along the ray
    torch.testing.assert_close(g.var, disc * (1 - d * d), rtol=1e-5, atol=0)
    torch.testing.assert_close(g.mean, t * d, rtol=1e-6, atol=0)
    # a nearly zero width: the variance along the ray is t_delta^2 / 3 to first order, tiny
    h = torch.tensor(t * 1e-3)
    thin = conical_frustum_gaussian(d, torch.tensor(t) - h, torch.tensor(t) + h, torch.tensor(0.0))
    torch.testing.assert_close(thin.var, (h**2 / 3) * d * d, rtol=1e-3, atol=0)


def test_the_frustum_of_the_origin_has_no_nan_in_value_or_gradient():
    t0 = torch.tensor([0.0, 0.0, 1e-12, 0.0], requires_grad=True)
    t1 = torch.tensor([0.0, 1e-12, 1e-12, 1e-30], requires_grad=True)
    r = torch.tensor([0.1, 0.1, 0.0, 1.0], requires_grad=True)
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    g = conical_frustum_gaussian(d, t0, t1, r)
    assert torch.isfinite(g.mean).all() and torch.isfinite(g.var).all()
    assert (g.var >= 0).all() and g.mean[0].abs().max() == 0 and g.var[0].abs().max() == 0
    (g.mean.sum() + g.var.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in (t0, t1, r))
    # q = t_delta^2 / (3 t_mu^2 + t_delta^2): 1/4 from the apex, 0 for a point, at any scale
    for s in (1e-30, 1.0, 1e30):
        torch.testing.assert_close(
            frustum_shape_ratio(torch.tensor([s, 0.0, s]), torch.tensor([s, 0.0, 0.0])),
            torch.tensor([0.25, 0.0, 0.0]),
        )


def test_frustum_gaussian_gradcheck():
    d = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
    t0 = (torch.rand(5, dtype=torch.float64) + 0.1).requires_grad_()
    t1 = (t0.detach() + torch.rand(5, dtype=torch.float64) + 0.05).requires_grad_()
    r = (torch.rand(5, dtype=torch.float64) * 0.1).requires_grad_()
    d.requires_grad_()
    assert torch.autograd.gradcheck(
        lambda *a: tuple(conical_frustum_gaussian(*a)), (d, t0, t1, r), eps=1e-6, atol=1e-5
    )


@pytest.mark.parametrize("include_input", [True, False])
def test_ipe_at_zero_variance_is_pe(include_input):
    mean = torch.rand(7, 3) * 2 - 1  # [n, 3]
    ipe = integrated_positional_encoding(mean, torch.zeros(7, 3), 5, include_input)
    pe = positional_encoding(mean, 5, include_input)
    assert ipe.shape == pe.shape == (7, 3 * (int(include_input) + 2 * 5))
    torch.testing.assert_close(ipe, pe, rtol=0, atol=0)


def test_ipe_fades_the_frequencies_finer_than_the_variance():
    mean = torch.rand(64, 3) * 2 - 1
    var = torch.full((64, 3), 1e-4)  # sd 0.01: level l fades by exp(-0.5 4^l pi^2 1e-4)
    enc = integrated_positional_encoding(mean, var, 10)[:, 3:].reshape(64, 10, 2, 3)  # [n, L, 2, 3]
    fade = torch.exp(-0.5 * 4.0 ** torch.arange(10) * math.pi**2 * 1e-4)  # [L]
    # |(sin, cos)| of each coordinate is exactly the level's fade factor
    torch.testing.assert_close(enc.norm(dim=2), fade[None, :, None].expand(64, 10, 3))
    assert enc[:, :2].abs().max() > 0.99 and enc[:, 8:].abs().max() < 1e-13  # level 8: e^-32


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e6])
def test_ipe_is_bounded_and_finite_for_any_variance(scale):
    mean = ((torch.rand(16, 3) * 2 - 1) * scale).requires_grad_()
    var = torch.full((16, 3), 1e6, requires_grad=True)
    enc = integrated_positional_encoding(mean, var, 16)  # 2^15 pi: float32's worst case
    assert torch.isfinite(enc).all() and enc[:, 3:].abs().max() < 1e-30  # every frequency faded
    torch.testing.assert_close(enc[:, :3], mean)  # the identity part stays the mean
    enc.sum().backward()
    assert torch.isfinite(mean.grad).all() and torch.isfinite(var.grad).all()
    tiny = integrated_positional_encoding(mean.detach(), torch.full((16, 3), 1e-24), 16)
    assert torch.isfinite(tiny).all() and tiny[:, 3:].abs().max() <= 1.0


def test_ipe_gradcheck():
    mean = (torch.rand(4, 3, dtype=torch.float64) * 2 - 1).requires_grad_()
    var = (torch.rand(4, 3, dtype=torch.float64) * 1e-2).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda m, v: integrated_positional_encoding(m, v, 4), (mean, var), eps=1e-6, atol=1e-5
    )


def twin_fields() -> tuple[NerfMLP, NerfMLP]:
    """A pe and an ipe field holding the same weights (the layer shapes are the same)."""
    torch.manual_seed(0)
    pe = NerfMLP(SMALL)
    ipe = NerfMLP(C.MlpFieldConfig(**{**vars(SMALL), "encoding": "ipe"}))
    ipe.load_state_dict(pe.state_dict())
    return pe, ipe


def test_ipe_field_of_points_is_the_pe_field_and_keeps_the_two_argument_call():
    pe, ipe = twin_fields()
    x = torch.rand(10, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    a, b, c = pe(x, d), ipe(x, d), ipe(x, d, torch.zeros(10, 3))
    for o in (b, c):
        torch.testing.assert_close(o.rgb, a.rgb, rtol=0, atol=0)
        torch.testing.assert_close(o.sigma, a.sigma, rtol=0, atol=0)
    blurred = ipe(x, d, torch.full((10, 3), 1e-3))
    assert not torch.allclose(blurred.sigma, a.sigma)
    # a pe field reads no variance
    torch.testing.assert_close(pe(x, d, torch.full((10, 3), 1e-3)).sigma, a.sigma)


def test_ipe_without_positional_encoding_is_refused():
    with pytest.raises(ConfigError, match="positional_encoding"):
        NerfMLP(C.MlpFieldConfig(positional_encoding=False, encoding="ipe"))


def model_of(field: NerfMLP, scale: float = 1.0) -> NerfModel:
    box = SceneBox((-scale,) * 3, (scale,) * 3)
    return NerfModel(field, field, box, C.SamplingConfig(n_coarse=8, n_fine=8), (1.0, 1.0, 1.0))


def rays_at(scale: float = 1.0, radii: float | None = 0.02) -> RayBatch:
    u = torch.linspace(-0.3, 0.3, 3)
    dx, dy = torch.meshgrid(u, u, indexing="xy")
    d = torch.nn.functional.normalize(torch.stack([dx, dy, -torch.ones(3, 3)], -1), dim=-1)
    o = torch.tensor([0.0, 0.0, 3.0 * scale]).expand(9, 3)
    return RayBatch(o, d.reshape(9, 3), None if radii is None else torch.full((9,), radii))


def test_the_paper_model_with_ipe_renders_footprints():
    pe, ipe = twin_fields()
    m_pe, m_ipe = model_of(pe), model_of(ipe)
    with torch.no_grad():
        out = m_ipe(rays_at())
        assert out.fine.rgb.shape == (9, 3)
        assert out.fine.opacity.shape == out.fine.depth.shape == (9, 1)
        assert torch.isfinite(out.fine.rgb).all() and torch.isfinite(out.coarse.rgb).all()
        # the pe model reads no radii; the ipe model's render depends on them
        torch.testing.assert_close(m_pe(rays_at()).fine.rgb, m_pe(rays_at(radii=None)).fine.rgb)
        assert not torch.allclose(out.fine.rgb, m_ipe(rays_at(radii=0.0)).fine.rgb)
        # no radii: radius 0 (the variance along the ray only)
        torch.testing.assert_close(
            m_ipe(rays_at(radii=None)).fine.rgb, m_ipe(rays_at(radii=0.0)).fine.rgb
        )
        # mesh export and the viewer evaluate points: the plain PE of the same weights
        x = torch.rand(6, 3) * 2 - 1
        torch.testing.assert_close(m_ipe.density_fn()(x), m_pe.density_fn()(x), rtol=0, atol=0)
        torch.testing.assert_close(m_ipe.colour_field()(x, x).rgb, pe(x, x).rgb, rtol=0, atol=0)


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_radii_need_no_rescaling_with_the_scene(scale):
    """Radii are per unit ray_t: the same cones through a scene scaled by s render the same."""
    _, ipe = twin_fields()
    with torch.no_grad():
        ref = model_of(ipe)(rays_at())
        out = model_of(ipe, scale)(rays_at(scale))
    torch.testing.assert_close(out.fine.rgb, ref.fine.rgb, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.fine.depth / scale, ref.fine.depth, atol=1e-4, rtol=1e-4)


IPE_TINY = C.replace(
    tiny_mlp(depth=2, width=32, color_width=16, pos_freqs=4, samples=8),
    field={"encoding": "ipe"},
    train={"iters": 1, "batch_rays": 64, "ckpt_every": 0, "log_every": 1},
)


def test_one_training_step_with_ipe_changes_the_weights():
    model = make_model(IPE_TINY, SceneBox((-1.0,) * 3, (1.0,) * 3), (1.0, 1.0, 1.0))
    assert model.coarse.integrates_frustums and model.fine.integrates_frustums
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    g = torch.Generator().manual_seed(0)
    r = train_step(model, opt, rays_at(), torch.full((9, 3), 0.5), g, 1e-3, None)
    assert math.isfinite(r.loss)
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))


def test_a_one_step_run_with_ipe(default_tiny, tmp_path):
    res = train(IPE_TINY, default_tiny, tmp_path / "run")
    assert res.steps == 1 and math.isfinite(res.final_loss)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["field"]["encoding"] == "ipe"


def _train_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(["data", "--out", "/nonexistent/run", *argv])


def test_the_encoding_flag_sets_the_paper_field_and_is_refused_on_the_hash_grid():
    assert cli.config_from_args(_train_args("--preset", "paper")).field.encoding == "pe"
    cfg = cli.config_from_args(_train_args("--preset", "paper-small", "--encoding", "ipe"))
    assert cfg.field.encoding == "ipe"
    with pytest.raises(ConfigError, match=r"--encoding .* 'hashgrid' field.*paper"):
        cli.config_from_args(_train_args("--preset", "fast", "--encoding", "ipe"))
