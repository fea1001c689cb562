"""Fast fields: fused kernel vs reference, hash indexing bounds, occupancy safety,
packed rendering."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from nerf import config as C
from nerf.components import encodings
from nerf.components.encodings import (
    hash_encode_reference,
    hash_indices,
    level_resolutions,
    sh_encode,
)
from nerf.components.occupancy import OccupancyGrid
from nerf.config import HashGridFieldConfig
from nerf.fields.hashgrid import FastField
from nerf.fields.mlp import FieldOutput
from nerf.kernels import extensions as kernels
from nerf.models.fast import FastModel
from nerf.types import RayBatch, SceneBox

needs_kernel = pytest.mark.skipif(
    not kernels.available(torch.device("cpu")), reason=f"no fused kernel: {kernels.status()}"
)


@needs_kernel
@pytest.mark.parametrize("features,log2t", [(2, 12), (4, 14), (1, 19)])
def test_fused_hash_encoding_equals_reference(features, log2t):
    torch.manual_seed(0)
    res = level_resolutions(8, 4, 300)
    table = (torch.rand(8, 2**log2t, features) * 2 - 1).requires_grad_()
    x = torch.rand(3000, 3) * 2.4 - 1.2  # some points outside the box
    x[:10] = torch.tensor([1.0, -1.0, 1.0])  # exactly on the boundary
    fused = kernels.hash_encode(x, table, res)
    # Same float32 arithmetic as the reference: equal to rounding; float64 reference:
    # to float32 precision.
    torch.testing.assert_close(fused, hash_encode_reference(x, table, res), atol=2e-6, rtol=1e-5)
    ref = hash_encode_reference(x.double(), table.double(), res)
    torch.testing.assert_close(fused.double(), ref, atol=1e-4, rtol=1e-4)
    cot = torch.randn_like(fused)
    (g_ref,) = torch.autograd.grad((hash_encode_reference(x, table, res) * cot).sum(), table)
    (g_fused,) = torch.autograd.grad((fused * cot).sum(), table)
    torch.testing.assert_close(g_fused, g_ref, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("res,log2t", [(16, 19), (64, 12), (2048, 19)])
def test_hash_indices_stay_inside_the_table(res, log2t):
    t = 2**log2t
    pts = torch.tensor(
        [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [5.0, -7.0, 0.3], [0.999999, -0.999999, 0.0]]
    )
    u = (pts.clamp(-1, 1) + 1) / 2 * res
    p0 = torch.floor(u).clamp(0, res - 1).long()
    corners = (
        p0[:, None, :] + torch.tensor([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])[None]
    )
    idx = hash_indices(corners, res, t)
    assert idx.min() >= 0 and idx.max() < t
    if (res + 1) ** 3 <= t:  # dense levels are injective
        all_c = torch.stack(
            torch.meshgrid(*[torch.arange(res + 1)] * 3, indexing="ij"), -1
        ).reshape(-1, 3)
        assert len(torch.unique(hash_indices(all_c, res, t))) == len(all_c)


def test_sh_encoding_is_orthonormal():
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(200_000, 3, generator=g), dim=-1)
    y = sh_encode(d, 4)
    gram = 4 * math.pi * (y.T @ y) / len(d)  # Monte-Carlo integral over the sphere
    torch.testing.assert_close(gram, torch.eye(16), atol=0.03, rtol=0)


class SphereField(torch.nn.Module):
    """Analytic field: density ``rho`` inside a sphere, position-coloured."""

    def __init__(self, radius=0.5, rho=100.0, centre=(0.1, -0.2, 0.0)):
        super().__init__()
        self.r, self.rho = radius, rho
        self.register_buffer("c", torch.tensor(centre))
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def density(self, x):
        return (
            torch.where(torch.linalg.norm(x - self.c, dim=-1) < self.r, self.rho, 0.0)
            + 0 * self.dummy
        )

    def forward(self, x, d):
        return FieldOutput(0.5 + 0.5 * torch.tanh(2 * x), self.density(x)[:, None])


def test_occupancy_grid_never_culls_dense_cells():
    field = SphereField()
    grid = OccupancyGrid(32, step=0.01)
    g = torch.Generator().manual_seed(1)
    grid.update(field.density, g)
    # Sample every cell densely (4^3 points);
    # any cell holding density above the threshold is occupied.
    r = grid.res
    sub = (
        torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5
    ) / 4
    centres = grid.cell_centres()
    pts = centres[:, None, :] + (sub[None] - 0.5) * (2.0 / r)
    dense = (field.density(pts.reshape(-1, 3)).reshape(len(centres), -1) > grid.threshold).any(1)
    assert dense.sum() > 100
    assert grid.occupied[dense].all()
    assert grid.occupied_fraction() < 0.3  # and it does cull empty space


def _fast_model(field, occupancy_res=32, early_stop=1e-4):
    cfg = C.get_preset("fast")
    sampling = C.replace(
        cfg,
        sampling={
            "occupancy_resolution": occupancy_res,
            "march_steps": 512,
            "early_stop_eps": early_stop,
        },
    ).sampling
    m = FastModel(cfg.field, sampling, SceneBox((-1.0,) * 3, (1.0,) * 3), (1.0, 1.0, 1.0))
    m.field = field
    return m


def test_empty_space_skipping_does_not_change_the_image():
    field = SphereField()
    g = torch.Generator().manual_seed(0)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(400, 3)
    d = torch.nn.functional.normalize(
        torch.randn(400, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    full = _fast_model(field, early_stop=0.0)  # all cells occupied, no early termination
    a = full(RayBatch(o, d))
    skip = _fast_model(field)
    skip.grid.update(field.density, g)
    b = skip(RayBatch(o, d))
    torch.testing.assert_close(b.fine.rgb, a.fine.rgb, atol=2e-3, rtol=0)
    torch.testing.assert_close(b.fine.opacity, a.fine.opacity, atol=2e-3, rtol=0)
    assert b.n_samples < 0.5 * a.n_samples  # and it evaluates far fewer samples
    hit = a.fine.opacity[:, 0] > 0.99
    assert hit.any() and (~hit).any()


def test_fast_model_gradients_reach_the_table():
    cfg = C.get_preset("fast")
    m = FastModel(
        C.replace(cfg, field={"log2_table_size": 12, "finest_resolution": 64}).field,
        cfg.sampling,
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        (1.0, 1.0, 1.0),
    )
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(64, 3)
    d = torch.nn.functional.normalize(
        torch.randn(64, 3) * 0.2 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    r = m(RayBatch(o, d), train=True)
    r.fine.rgb.sum().backward()
    assert m.field.grid.table.grad is not None and m.field.grid.table.grad.abs().sum() > 0
    assert torch.isfinite(m.field.grid.table.grad).all()


def test_ablation_switches_on_the_fast_field():
    cfg = C.get_preset("fast")
    box = SceneBox((-1.0,) * 3, (1.0,) * 3)
    no_enc = FastModel(
        C.replace(cfg, field={"positional_encoding": False}).field,
        cfg.sampling,
        box,
        (1.0, 1.0, 1.0),
    )
    assert no_enc.field.grid is None and no_enc.field.density_net[0].in_features == 3
    no_occ = FastModel(
        cfg.field, C.replace(cfg, sampling={"hierarchical": False}).sampling, box, (1.0, 1.0, 1.0)
    )
    for step in range(0, 200, 16):
        no_occ.before_step(step, None)
    assert int(no_occ.grid.updates) == 0 and bool(no_occ.grid.occupied.all())


def test_one_pass_rendering_equals_packed_compositing():
    """The gradient-free renderer (one field evaluation per sample)
    equals the training-path compositing."""
    field = SphereField()
    g = torch.Generator().manual_seed(3)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(300, 3)
    d = torch.nn.functional.normalize(
        torch.randn(300, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    m = _fast_model(field, early_stop=1e-4)
    m.grid.update(field.density, g)
    with torch.no_grad():
        fast = m(RayBatch(o, d), train=False)
    with torch.enable_grad():
        ref = m(
            RayBatch(o, d), train=False
        )  # grad mode: march, terminate, composite packed samples
    # The one-pass renderer also keeps the samples of a ray's last segment behind termination, whose
    # transmittance is below early_stop_eps = 1e-4: the two agree to about that.
    torch.testing.assert_close(fast.fine.rgb, ref.fine.rgb.detach(), atol=3e-4, rtol=0)
    torch.testing.assert_close(fast.fine.opacity, ref.fine.opacity.detach(), atol=3e-4, rtol=0)
    torch.testing.assert_close(fast.fine.depth, ref.fine.depth.detach(), atol=1e-3, rtol=0)


def test_samples_per_ray_is_a_float_mean_even_without_samples():
    """``RenderResult.n_samples`` is a mean over rays (a float), also when no ray has a sample."""
    m = _fast_model(
        SphereField(), early_stop=0.0
    )  # all cells occupied: every step inside the box is a sample
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(8, 3)
    d = torch.tensor([[0.0, 0.0, -1.0]]).expand(8, 3)
    hit = m(RayBatch(o, d), train=True)
    assert type(hit.n_samples) is float and hit.n_samples == pytest.approx(2.0 / m.step, abs=1.0)
    miss = m(RayBatch(o, -d), train=True)  # rays leaving the box: nothing to sample
    assert type(miss.n_samples) is float and miss.n_samples == 0.0
    with torch.no_grad():
        rendered = m(RayBatch(o, d))
    assert type(rendered.n_samples) is float and rendered.n_samples > 0


def test_the_docs_name_only_the_kernels_that_exist():
    """The fused kernels are the C++/OpenMP CPU sources in nerf/kernels/csrc;
    no docstring promises a CUDA one."""
    csrc = Path(kernels.__file__).parent / "csrc"
    assert sorted(p.name for p in csrc.iterdir() if p.suffix in (".cpp", ".cu", ".cuh")) == [
        "hashgrid.cpp",
        "march.cpp",
    ]
    for doc in (encodings.__doc__, kernels.__doc__, encodings.HashGrid.__doc__):
        assert "cuda" not in doc.lower()
    assert "csrc/hashgrid.cpp" in encodings.__doc__ and "OpenMP" in encodings.__doc__
    assert not kernels.available(torch.device("meta"))  # any device but the CPU runs the reference


def test_residual_colour_starts_lambertian_and_learns_the_direction():
    from nerf.config import HashGridFieldConfig
    from nerf.fields.hashgrid import FastField

    torch.manual_seed(0)
    f = FastField(
        HashGridFieldConfig(
            levels=4, log2_table_size=10, hidden_width=16, sh_degree=3, color_model="residual"
        ),
        use_kernel=False,
    )
    x = torch.rand(64, 3) * 2 - 1
    d1 = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    d2 = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    torch.testing.assert_close(
        f(x, d1).rgb, f(x, d2).rgb
    )  # zero residual: colour ignores the direction
    f(x, d1).rgb.sum().backward()
    assert f.residual_net[-1].weight.grad.abs().sum() > 0  # ... but the direction can be learned
    off = FastField(
        HashGridFieldConfig(
            levels=4,
            log2_table_size=10,
            hidden_width=16,
            view_dependence=False,
            color_model="residual",
        ),
        use_kernel=False,
    )
    assert off.residual_net is None


@pytest.mark.parametrize("contracted", [False, True])
def test_the_regularisers_are_returned_only_when_asked_and_only_while_training(contracted):
    cfg = C.get_preset("fast")
    field = C.replace(cfg, field={"log2_table_size": 12, "finest_resolution": 64}).field
    box = SceneBox((-1.0,) * 3, (1.0,) * 3)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(64, 3)
    d = torch.nn.functional.normalize(
        torch.randn(64, 3, generator=torch.Generator().manual_seed(1)) * 0.2
        + torch.tensor([0.0, 0.0, -1.0]),
        dim=-1,
    )
    plain = FastModel(field, cfg.sampling, box, (1.0, 1.0, 1.0), contracted=contracted)
    assert plain(RayBatch(o, d), train=True).regulariser is None
    for asked in ({"distortion": "on"},):
        m = FastModel(
            field,
            C.replace(cfg, sampling=asked).sampling,
            box,
            (1.0, 1.0, 1.0),
            contracted=contracted,
        )
        assert m(RayBatch(o, d), train=False).regulariser is None  # a render has no loss
        reg = m(RayBatch(o, d), generator=torch.Generator().manual_seed(0), train=True).regulariser
        assert reg is not None and reg.ndim == 0 and torch.isfinite(reg) and reg > 0
        reg.backward()
        assert m.field.grid.table.grad.abs().sum() > 0  # the term moves the field


def test_the_opponent_colour_basis_is_a_rotation_of_the_rgb_head():
    # The same field in either basis: the RGB head whose last layer is the opponent head's rotated
    # into RGB gives the same colours (only the optimiser sees a different parameterisation).
    from nerf.components.colour import OPPONENT

    cfg = HashGridFieldConfig(
        levels=4, log2_table_size=10, finest_resolution=64, hidden_width=16, view_dependence=False
    )
    torch.manual_seed(0)
    opp = FastField(dataclasses.replace(cfg, color_basis="opponent"), use_kernel=False)
    rgb = FastField(cfg, use_kernel=False)
    rgb.load_state_dict(opp.state_dict())
    x, d = torch.rand(256, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(256, 3), dim=-1)
    assert not torch.allclose(
        opp(x, d).rgb, rgb(x, d).rgb, atol=1e-3
    )  # the same weights differ: a real rotation
    m = torch.tensor(OPPONENT)
    with torch.no_grad():
        rgb.color_net[-1].weight.copy_(m.T @ opp.color_net[-1].weight)
        rgb.color_net[-1].bias.copy_(opp.color_net[-1].bias @ m)
    a, b = opp(x, d), rgb(x, d)
    assert torch.allclose(a.rgb, b.rgb, atol=1e-6) and torch.equal(a.sigma, b.sigma)


def test_rendering_skips_the_colour_of_unseen_samples_and_changes_the_image_by_at_most_eps():
    from nerf.components.occupancy import SplitField, render_terminated
    from nerf.models.vanilla import normalise_rays

    cfg = C.get_preset("fast")
    field_cfg = dataclasses.replace(
        cfg.field, levels=4, log2_table_size=12, finest_resolution=64, hidden_width=16
    )
    torch.manual_seed(0)
    m = FastModel(
        field_cfg,
        C.replace(cfg, sampling={"march_steps": 256, "occupancy_resolution": 16}).sampling,
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        (1.0, 1.0, 1.0),
    )
    with torch.no_grad():
        m.field.density_net[-1].bias[0] = (
            6.0  # opaque within a few steps: most samples of a segment lie behind
        )
    g = torch.Generator().manual_seed(5)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(200, 3)
    d = torch.nn.functional.normalize(
        torch.randn(200, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    on, dn, near, far = normalise_rays(RayBatch(o, d), m.box)
    seen = []

    def colour(h, dd):
        seen.append(len(h))
        return m.field.colour(h, dd)

    eps = 1e-4
    with torch.no_grad():
        full = render_terminated(on, dn, near, far, m.grid, m.step, m.field, eps)
        split = render_terminated(
            on, dn, near, far, m.grid, m.step, SplitField(m.field.trunk, colour), eps
        )
    assert full[3] == split[3] > 0  # the same samples marched and their density evaluated
    assert sum(seen) < full[3] / 2  # but most of them get no colour
    torch.testing.assert_close(
        split[0], full[0], atol=eps, rtol=0
    )  # colour sums: what lies behind is < eps
    torch.testing.assert_close(
        split[1], full[1], atol=0, rtol=0
    )  # opacity and depth count every sample
    torch.testing.assert_close(split[2], full[2], atol=0, rtol=0)
    import nerf.models.fast as fast_mod

    passed = []
    orig = fast_mod.render_terminated
    fast_mod.render_terminated = lambda *a, **k: (passed.append(a[6]), orig(*a, **k))[1]
    try:
        with torch.no_grad():  # and the model's own render path takes the split
            m(RayBatch(o, d))
    finally:
        fast_mod.render_terminated = orig
    assert len(passed) == 1 and isinstance(passed[0], SplitField)
