"""Scene contraction and its ray spacing: closed forms, a float64 reference, extreme scales,
a render."""

from __future__ import annotations

import math

import pytest
import torch

from nerf import config as C
from nerf.components.contraction import FAR, contract, grid_coords, inf_norm, ray_spacing, u_of
from nerf.models.fast import FastModel
from nerf.types import RayBatch, SceneBox


def contract_reference(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360 Eq. 10 with the inf-norm, straight from the equation, in float64,
    point by point."""
    out = []
    for p in x.double():
        r = float(p.abs().max())
        out.append(p if r <= 1 else (2 - 1 / r) * p / r)
    return torch.stack(out)


def test_contraction_is_the_identity_inside_and_matches_the_equation_outside():
    g = torch.Generator().manual_seed(0)
    x = torch.cat(
        [
            torch.rand(200, 3, generator=g) * 2 - 1,  # inside
            torch.randn(200, 3, generator=g) * 10.0 ** torch.randint(-1, 8, (200, 1), generator=g),
        ]
    )
    torch.testing.assert_close(contract(x.double()), contract_reference(x), rtol=1e-12, atol=1e-12)
    inside = inf_norm(x) <= 1
    assert torch.equal(contract(x)[inside], x[inside])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_contraction_is_continuous_at_the_box_boundary(axis):
    e = torch.zeros(3, dtype=torch.float64)
    e[axis] = 1.0
    e = e + torch.tensor([0.0, 0.3, -0.2], dtype=torch.float64) * (
        1 - e
    )  # a point of the face, off its centre
    for eps in (1e-3, 1e-6, 1e-9):
        below, above = contract((e * (1 - eps))[None]), contract((e * (1 + eps))[None])
        assert float((above - below).abs().max()) < 4 * eps


def test_contracted_norm_is_monotonic_and_tends_to_two():
    r = torch.logspace(-3, 18, 2000, dtype=torch.float64)
    direction = torch.nn.functional.normalize(
        torch.tensor([0.3, -1.0, 0.5], dtype=torch.float64), dim=0
    )
    direction = (
        direction / direction.abs().max()
    )  # inf-norm 1: the point r * direction has inf-norm r
    y = inf_norm(contract(r[:, None] * direction))
    assert torch.all(y[1:] >= y[:-1])
    torch.testing.assert_close(y[r > 1], 2 - 1 / r[r > 1])  # the closed form of the contracted norm
    assert abs(float(y[-1]) - 2.0) < 1e-15
    assert (
        float(inf_norm(grid_coords(torch.tensor([[3e38, -3e38, 1.0]])))) <= 1.0
    )  # float32 max: still finite


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e3, 1e6, 1e18])
def test_contraction_is_finite_with_finite_gradients_at_every_scale(scale):
    x = (
        torch.randn(64, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * scale
    ).requires_grad_()
    y = contract(x)
    y.sum().backward()
    assert torch.isfinite(y).all() and torch.isfinite(x.grad).all()
    assert inf_norm(y).max() <= 2.0


def _rays():
    """Rays of every kind: through the box from outside, leaving it, from inside, missing it,
    along axes."""
    o = torch.tensor(
        [[3.0, 0, 0], [3, 0, 0], [0, 0, 0], [3, 5, 0], [0.5, 0.5, 0.5], [-4, 0.2, -0.1], [2, 2, 2]]
    )
    d = torch.tensor(
        [[-1.0, 0, 0], [1, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 1, 0], [1, 0, 0], [-1, -1, -1]]
    )
    return o, torch.nn.functional.normalize(d, dim=-1)


@pytest.mark.parametrize("q", [1.0, 0.3])
def test_spacing_is_linear_inside_and_inverts_exactly(q):
    o, d = _rays()
    sp = ray_spacing(o.double(), d.double(), q=q)
    u = sp.u_lo + torch.linspace(0, 1, 401, dtype=torch.float64)[None] * (sp.u_hi - sp.u_lo)
    t = sp.t_of(u)
    assert torch.all(t[:, 1:] >= t[:, :-1])  # monotonic
    ok = t < 1e8  # past that u(t) saturates in float64: the far end is where it is
    torch.testing.assert_close(u_of(sp, t)[ok], u[ok], rtol=0, atol=1e-9)
    inside = (u >= 0) & (u <= sp.p1 - sp.p0)
    torch.testing.assert_close(t[inside], (sp.p0 + u)[inside])  # linear inside the cube
    assert torch.all(
        sp.u_hi - sp.u_lo <= sp.p1 - sp.p0 + 2 * q / sp.r + 1e-12
    )  # bounded, however far
    # the ray through the box: in at t = 2, out at t = 4, as the slabs say
    assert (float(sp.p0[0]), float(sp.p1[0]), float(sp.r[0])) == (2.0, 4.0, 1.0)
    # a ray that misses it pivots at its closest approach, at the inf-norm there
    assert float(sp.p0[3]) == float(sp.p1[3]) == 3.0 and float(sp.r[3]) == 5.0


def test_spacing_reaches_effectively_infinity():
    o, d = _rays()
    sp = ray_spacing(o, d, q=0.5)
    assert torch.all(
        sp.t_of(sp.u_hi) >= 1e6
    )  # float32: u saturates near its end; the last interval ends at FAR
    assert torch.all(sp.t_of(sp.u_hi + 1.0) == FAR)


def _contracted_model():
    cfg = C.get_preset("fast")
    field = C.replace(
        cfg, field={"levels": 4, "log2_table_size": 12, "hidden_width": 16, "finest_resolution": 64}
    )
    sampling = C.replace(
        cfg,
        sampling={
            "march_steps": 64,
            "occupancy_resolution": 16,
            "contraction": "on",
            "contraction_steps": 16,
        },
    ).sampling
    torch.manual_seed(0)
    return FastModel(
        field.field,
        sampling,
        SceneBox((-1.0, -2.0, -1.0), (3.0, 1.0, 0.5)),
        (0.0, 0.0, 0.0),
        learned_background=True,
        contracted=True,
    )


@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6, 1e9])
def test_a_contracted_render_at_extreme_distances_is_finite(scale):
    m = _contracted_model()
    g = torch.Generator().manual_seed(0)
    o = torch.randn(96, 3, generator=g) * scale
    d = torch.nn.functional.normalize(torch.randn(96, 3, generator=g), dim=-1)
    d[:6] = torch.tensor(
        [[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    )  # along the axes
    d[6:12] = torch.nn.functional.normalize(-o[6:12], dim=-1)  # straight at the box from afar
    r = m(RayBatch(o, d), generator=g, train=True)
    (r.fine.rgb.sum() + r.fine.opacity.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    with torch.no_grad():
        q = m(RayBatch(o, d))
    for c in (r.fine, q.fine):
        assert (
            torch.isfinite(c.rgb).all()
            and torch.isfinite(c.opacity).all()
            and torch.isfinite(c.depth).all()
        )
        assert float(c.opacity.detach().max()) <= 1.0 + 1e-6


def test_a_contracted_model_sees_the_scene_outside_the_box():
    """A ray that misses the box still marches (to infinity),
    where an uncontracted model sees only background."""
    m = _contracted_model()
    o, d = torch.tensor([[10.0, 10.0, 10.0]]), torch.tensor([[1.0, 0.0, 0.0]])
    with torch.no_grad():
        r = m(RayBatch(o, d))
    assert r.n_samples > 0
    plain = FastModel(m.field.cfg, m.sampling, m.box, (0.0, 0.0, 0.0))
    with torch.no_grad():
        assert plain(RayBatch(o, d)).n_samples == 0


def test_contraction_needs_the_hash_grid_field():
    from nerf.models.registry import make_model
    from pipeline.core.errors import ConfigError

    with pytest.raises(ConfigError, match="hash-grid"):
        make_model(
            C.replace(C.get_preset("paper-small"), sampling={"contraction": "on"}),
            SceneBox((-1.0,) * 3, (1.0,) * 3),
            (1.0, 1.0, 1.0),
        )
    assert not make_model(
        C.get_preset("fast"), SceneBox((-1.0,) * 3, (1.0,) * 3), (1.0, 1.0, 1.0)
    ).contracted
    assert math.isfinite(FAR)
