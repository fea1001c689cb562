"""The fused marcher (nerf/kernels/csrc/march.cpp) against its plain-PyTorch twin, bit for bit,
uncontracted and contracted, and the renders of fast models with it against the forced fallback."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.components import occupancy as fast
from nerf.components.contraction import ray_spacing
from nerf.components.occupancy import OccupancyGrid, march, march_terminated, render_terminated
from nerf.components.samplers import ray_aabb
from nerf.kernels import extensions as kernels
from nerf.models.vanilla import normalise_rays
from nerf.types import RayBatch
from tests.nerf.components.test_contraction import _contracted_model
from tests.nerf.models.test_fast import SphereField, _fast_model

needs_marcher = pytest.mark.skipif(
    not kernels.march_available(torch.device("cpu")),
    reason=f"no fused marcher: {kernels.march_status()}",
)

STEP = 2.0 * math.sqrt(3.0) / 512  # a fast model's step (march_steps = 512)


def _rays(n: int, g: torch.Generator):
    """Half from outside the box aimed near its centre (some miss), half starting inside it."""
    m = n // 2
    outside = torch.nn.functional.normalize(torch.randn(m, 3, generator=g), dim=-1) * 3.0
    aim = torch.randn(m, 3, generator=g) * 0.8 - outside
    inside = torch.rand(n - m, 3, generator=g) * 1.8 - 0.9
    o = torch.cat([outside, inside])
    d = torch.nn.functional.normalize(torch.cat([aim, torch.randn(n - m, 3, generator=g)]), dim=-1)
    b = ray_aabb(o, d, -torch.ones(3), torch.ones(3))
    return o, d, b.near, b.far


def _grid(res: int, p: float, g: torch.Generator) -> OccupancyGrid:
    grid = OccupancyGrid(res, STEP)
    grid.occupied.copy_(torch.rand(res**3, generator=g) < p)
    return grid


def _fused(o, d, near, far, grid, step, u, k0, k1):
    return kernels.march_range(o, d, near, far, u, grid.occupied, grid.res, step, k0, k1)


def _assert_same(o, d, near, far, grid, step, u, k0, k1):
    ray, k, t = _fused(o, d, near, far, grid, step, u, k0, k1)
    ref_ray, ref_k, ref_t, ref_u = fast._march_range_reference(
        o, d, near, far, grid, step, u, k0, k1
    )
    assert ref_u is None
    assert ray.dtype == k.dtype == torch.int64 and t.dtype == torch.float32
    assert torch.equal(ray, ref_ray) and torch.equal(k, ref_k) and torch.equal(t, ref_t)
    return len(t)


def _n_steps(near, far, step):
    return max(math.ceil(float((far - near).max()) / step), 0) if len(near) else 0


@needs_marcher
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("res", [1, 16, 64])
@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])  # empty, random, all occupied
def test_fused_march_equals_reference(seed, res, p):
    g = torch.Generator().manual_seed(seed)
    o, d, near, far = _rays(256, g)
    assert (near == far).any() and (near == 0).any()  # some rays miss; some start inside the box
    grid = _grid(res, p, g)
    u = torch.rand(len(o), 1, generator=g)
    m = _assert_same(o, d, near, far, grid, STEP, u, 0, _n_steps(near, far, STEP))
    assert (m > 0) == bool(grid.occupied.any())


@needs_marcher
@pytest.mark.parametrize("step", [STEP, 0.0137, 0.25])
def test_fused_march_equals_reference_outside_the_box_and_without_jitter(step):
    """Steps beyond the box (cells clamped to the border), far-away origins, un-normalised
    directions, the rendering jitter u = 0.5, and near == far for every other ray."""
    g = torch.Generator().manual_seed(7)
    n = 200
    o = (
        torch.randn(n, 3, generator=g)
        * torch.tensor([1.0, 10.0, 1e3]).repeat_interleave(n // 3 + 1)[:n, None]
    )
    d = torch.randn(n, 3, generator=g) * 2.0
    near = torch.rand(n, 1, generator=g) * 0.5
    far = near + torch.rand(n, 1, generator=g) * 4.0
    far[::2] = near[::2]
    grid = _grid(32, 0.5, g)
    for u in (torch.full((n, 1), 0.5), torch.rand(n, 1, generator=g)):
        assert _assert_same(o, d, near, far, grid, step, u, 0, _n_steps(near, far, step)) > 0


@needs_marcher
def test_fused_march_equals_reference_by_segments():
    """``k0 > 0`` (early termination's segments), a segment past every ray's end, an empty range,
    no rays."""
    g = torch.Generator().manual_seed(3)
    o, d, near, far = _rays(128, g)
    grid = _grid(16, 0.4, g)
    u = torch.rand(len(o), 1, generator=g)
    k_max = _n_steps(near, far, STEP)
    for k0 in range(0, k_max + 64, 32):
        _assert_same(o, d, near, far, grid, STEP, u, k0, k0 + 32)
    assert _assert_same(o, d, near, far, grid, STEP, u, 5, 5) == 0
    e = torch.zeros(0, 1)
    assert _assert_same(torch.zeros(0, 3), torch.zeros(0, 3), e, e, grid, STEP, e, 0, 100) == 0


@needs_marcher
def test_fused_marcher_reports_bad_inputs():
    g = torch.Generator().manual_seed(0)
    o, d, near, far = _rays(8, g)
    grid = _grid(8, 0.5, g)
    u = torch.rand(8, 1, generator=g)
    with pytest.raises(RuntimeError, match="o must be float32"):
        _fused(o.double(), d, near, far, grid, STEP, u, 0, 10)
    with pytest.raises(RuntimeError, match=r"near must be \[8, 1\]"):
        _fused(o, d, near[:, 0], far, grid, STEP, u, 0, 10)
    with pytest.raises(RuntimeError, match="occupied must be bool"):
        kernels.march_range(o, d, near, far, u, grid.occupied, 4, STEP, 0, 10)
    with pytest.raises(RuntimeError, match=r"res must be in \[1, 1290\]"):
        kernels.march_range(
            o, d, near, far, u, grid.occupied, kernels.MARCH_MAX_RES + 1, STEP, 0, 10
        )
    with pytest.raises(RuntimeError, match=r"steps must lie in \[-2\^24, 2\^24\]"):
        _fused(o, d, near, far, grid, STEP, u, 0, kernels.MARCH_MAX_STEPS + 1)


@needs_marcher
def test_march_range_runs_the_kernel_only_where_it_is_exact(monkeypatch):
    """Uncontracted float32: the kernel. A gradient asked of t, float64 rays, a grid or a step range
    past the kernel's int32 indices: PyTorch. (Contracted rays:
    test_march_range_runs_the_contracted_kernel_...)"""
    calls = []
    real = kernels.march_range
    monkeypatch.setattr(kernels, "march_range", lambda *a: calls.append(1) or real(*a))
    g = torch.Generator().manual_seed(0)
    o, d, near, far = _rays(16, g)
    grid = _grid(8, 1.0, g)
    u = torch.rand(16, 1, generator=g)
    fast._march_range(o, d, near, far, grid, STEP, u, 0, 64)
    assert calls == [1]
    _, _, t, _ = fast._march_range(o, d, near.clone().requires_grad_(), far, grid, STEP, u, 0, 64)
    assert t.requires_grad
    fast._march_range(
        o.double(), d.double(), near.double(), far.double(), grid, STEP, u.double(), 0, 64
    )
    sp = ray_spacing(o, d, q=STEP * 4)
    fast._march_range(o, d, near, far, grid, STEP, u, 0, 64, sp)
    with monkeypatch.context() as mp:
        mp.setattr(kernels, "MARCH_MAX_STEPS", 63)
        fast._march_range(o, d, near, far, grid, STEP, u, 0, 64)
        mp.setattr(kernels, "MARCH_MAX_RES", grid.res - 1)
        fast._march_range(o, d, near, far, grid, STEP, u, 0, 8)
    assert calls == [1]
    fast._march_range(o, d, near, far, grid, STEP, u, 0, 64)
    assert calls == [1, 1]  # the same call as the first, with the limits back


def _sphere_model():
    field = SphereField()
    m = _fast_model(field, occupancy_res=16)
    m.grid.update(field.density, torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(96, 3)
    d = torch.nn.functional.normalize(
        torch.randn(96, 3, generator=g) * 0.25 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    return m, field, RayBatch(o, d)


def _marched(m, field, rays):
    """Everything the marcher feeds: march, march_terminated,
    render_terminated and the model's two paths."""
    o, d, near, far = normalise_rays(rays, m.box)
    p = march(o, d, near, far, m.grid, m.step, torch.Generator().manual_seed(2), True)
    q = march_terminated(
        o, d, near, far, m.grid, m.step, torch.Generator().manual_seed(2), True, field.density, 1e-4
    )
    r = render_terminated(o, d, near, far, m.grid, m.step, field, 1e-4)
    train = m(rays, torch.Generator().manual_seed(4), train=True).fine
    with torch.no_grad():
        render = m(rays).fine
    return [*p[:3], *q[:3], *r, train.rgb, train.opacity, render.rgb, render.depth]


@needs_marcher
def test_fast_model_results_are_unchanged_by_the_kernel(monkeypatch):
    m, field, rays = _sphere_model()
    with_kernel = _marched(m, field, rays)
    assert len(with_kernel[0]) > 0 and 0 < m.grid.occupied_fraction() < 0.5
    monkeypatch.setattr(kernels, "march_available", lambda device: False)
    fallback = _marched(m, field, rays)
    for a, b in zip(with_kernel, fallback, strict=True):
        assert a == b if isinstance(a, int) else torch.equal(a, b)


# ---- contracted rays (nerf.components.contraction) ----
# steps in the stepping coordinate, the grid in contracted space

AXES = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


def _contracted_rays(n: int, g: torch.Generator):
    """Unit rays of five kinds, a fifth each: from inside the box; from outside aimed near its
    centre; from outside aimed away, most missing the cube (pivot at the closest approach, r_p > 1);
    from far away (|o| ~ 1e3); along the axes from inside and outside (the last fifth)."""
    m = n // 5
    inside = torch.rand(m, 3, generator=g) * 1.8 - 0.9
    outside = torch.nn.functional.normalize(torch.randn(3 * m, 3, generator=g), dim=-1) * 3.0
    outside[2 * m :] *= 3e2
    o = torch.cat([inside, outside, torch.randn(n - 4 * m, 3, generator=g) * 1.5])
    d = torch.cat(
        [
            torch.randn(m, 3, generator=g),
            torch.randn(m, 3, generator=g) * 0.8 - outside[:m],  # at the box
            outside[m : 2 * m] + torch.randn(m, 3, generator=g),  # away from it
            torch.randn(m, 3, generator=g) * 100.0
            - outside[2 * m :],  # from afar, at the box or near it
            AXES[torch.arange(n - 4 * m) % 6],
        ]
    )
    return o, torch.nn.functional.normalize(d, dim=-1)


def _assert_same_contracted(o, d, grid, step, u, k0, k1, sp):
    ray, k, t, s = kernels.march_range_contracted(
        o, d, u, sp, grid.occupied, grid.res, step, k0, k1
    )
    ref = fast._march_range_reference(o, d, None, None, grid, step, u, k0, k1, sp)
    assert ray.dtype == k.dtype == torch.int64 and t.dtype == s.dtype == torch.float32
    for a, b in zip((ray, k, t, s), ref, strict=True):
        assert torch.equal(a, b)
    return len(t)


def _n_steps_contracted(sp, step):
    return max(math.ceil(float((sp.u_hi - sp.u_lo).max()) / step), 0) if len(sp.u_lo) else 0


def _scene_grid(res: int) -> OccupancyGrid:
    """A capture's grid, in grid coordinates: a ground slab along the bottom (out to infinity), a
    sphere in the centre and the outer shell (the sky)."""
    grid = OccupancyGrid(res, STEP)
    c = grid.cell_centres()
    grid.occupied.copy_(
        ((c[:, 2] > -0.5) & (c[:, 2] < -0.4)) | (c.norm(dim=-1) < 0.2) | (c.abs().amax(-1) > 0.9)
    )
    return grid


@needs_marcher
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(
    "q_steps", [1.0, 16.0, 256.0]
)  # the spacing's scale: steps from the cube to infinity
@pytest.mark.parametrize("p", [0.0, 0.05, 1.0])  # empty, sparse, all occupied
def test_fused_contracted_march_equals_reference(seed, q_steps, p):
    g = torch.Generator().manual_seed(seed)
    o, d = _contracted_rays(200, g)
    sp = ray_spacing(o, d, q=STEP * q_steps)
    assert (sp.r > 1).any() and (sp.r == 1).any()  # some rays miss the cube, some cross it
    assert (sp.u_lo < 0).any() and (sp.u_lo == 0).any()  # some start in front of it, some inside
    grid = _grid(16, p, g)
    u = torch.rand(len(o), 1, generator=g)
    m = _assert_same_contracted(o, d, grid, STEP, u, 0, _n_steps_contracted(sp, STEP), sp)
    assert (m > 0) == (p > 0)


@needs_marcher
@pytest.mark.parametrize("res", [1, 64])
def test_fused_contracted_march_equals_reference_in_a_scene_without_jitter(res):
    """A realistic grid (ground, object, sky), the rendering jitter u = 0.5 and a coarse step,
    q = 1."""
    g = torch.Generator().manual_seed(5)
    o, d = _contracted_rays(300, g)
    grid = _scene_grid(res) if res > 1 else _grid(1, 1.0, g)
    for step, q in ((STEP, STEP * 16), (0.05, 1.0)):
        sp = ray_spacing(o, d, q=q)
        u = torch.full((len(o), 1), 0.5)
        assert (
            _assert_same_contracted(o, d, grid, step, u, 0, _n_steps_contracted(sp, step), sp) > 0
        )


@needs_marcher
def test_fused_contracted_march_equals_reference_by_segments():
    """``k0 > 0`` (early termination's segments, on a subset of rays as _segments selects them), a
    segment past every ray's end, an empty range, no rays."""
    g = torch.Generator().manual_seed(3)
    o, d = _contracted_rays(100, g)
    sp = ray_spacing(o, d, q=STEP * 16)
    grid = _grid(16, 0.4, g)
    u = torch.rand(len(o), 1, generator=g)
    k_max = _n_steps_contracted(sp, STEP)
    for k0 in range(0, k_max + 64, 32):
        _assert_same_contracted(o, d, grid, STEP, u, k0, k0 + 32, sp)
    some = torch.arange(0, len(o), 3)
    _assert_same_contracted(o[some], d[some], grid, STEP, u[some], 64, 96, sp.select(some))
    assert _assert_same_contracted(o, d, grid, STEP, u, 5, 5, sp) == 0
    e = torch.zeros(0, 3)
    assert (
        _assert_same_contracted(e, e, grid, STEP, torch.zeros(0, 1), 0, 100, ray_spacing(e, e)) == 0
    )


@needs_marcher
def test_fused_contracted_marcher_reports_bad_inputs():
    g = torch.Generator().manual_seed(0)
    o, d = _contracted_rays(10, g)
    sp = ray_spacing(o, d, q=STEP * 16)
    grid = _grid(8, 0.5, g)
    u = torch.rand(10, 1, generator=g)
    with pytest.raises(RuntimeError, match=r"p0 must be \[10, 1\]"):
        kernels.march_range_contracted(
            o, d, u, sp._replace(p0=sp.p0[:, 0]), grid.occupied, 8, STEP, 0, 10
        )
    with pytest.raises(RuntimeError, match="u_hi must be float32"):
        kernels.march_range_contracted(
            o, d, u, sp._replace(u_hi=sp.u_hi.double()), grid.occupied, 8, STEP, 0, 10
        )
    with pytest.raises(RuntimeError, match="occupied must be bool"):
        kernels.march_range_contracted(o, d, u, sp, grid.occupied, 4, STEP, 0, 10)


@needs_marcher
def test_march_range_runs_the_contracted_kernel_only_where_it_is_exact(monkeypatch):
    """Contracted float32: the kernel. A gradient asked of t or u (through the jitter or the
    spacing), float64 rays, a step range past the kernel's int32 indices: PyTorch."""
    calls = []
    real = kernels.march_range_contracted
    monkeypatch.setattr(kernels, "march_range_contracted", lambda *a: calls.append(1) or real(*a))
    g = torch.Generator().manual_seed(0)
    o, d = _contracted_rays(20, g)
    sp = ray_spacing(o, d, q=STEP * 16)
    grid = _grid(8, 1.0, g)
    u = torch.rand(20, 1, generator=g)
    fast._march_range(o, d, None, None, grid, STEP, u, 0, 64, sp)
    assert calls == [1]
    _, _, t, uu = fast._march_range(
        o, d, None, None, grid, STEP, u.clone().requires_grad_(), 0, 64, sp
    )
    assert t.requires_grad and uu.requires_grad
    _, _, t, _ = fast._march_range(
        o, d, None, None, grid, STEP, u, 0, 64, sp._replace(p0=sp.p0.requires_grad_())
    )
    assert t.requires_grad
    fast._march_range(
        o.double(),
        d.double(),
        None,
        None,
        grid,
        STEP,
        u.double(),
        0,
        64,
        ray_spacing(o.double(), d.double(), q=STEP * 16),
    )
    with monkeypatch.context() as mp:
        mp.setattr(kernels, "MARCH_MAX_STEPS", 63)
        fast._march_range(o, d, None, None, grid, STEP, u, 0, 64, sp)
    assert calls == [1]


def _contracted_scene_model():
    """A small contracted model over a scene grid,
    and rays from cameras inside the box and outside it."""
    m = _contracted_model()
    m.grid.occupied.copy_(_scene_grid(m.grid.res).occupied)
    g = torch.Generator().manual_seed(1)
    distance = torch.tensor(
        [[0.9], [0.8], [3.0], [20.0]]
    )  # two cameras inside the box, two outside
    eye = torch.nn.functional.normalize(torch.randn(4, 3, generator=g), dim=-1) * distance
    o = eye.repeat_interleave(24, 0)
    d = torch.nn.functional.normalize(-o + torch.randn(96, 3, generator=g) * 0.4, dim=-1)
    o = o * m.box.scale + m.box.centre.float()  # normalised -> world
    return m, RayBatch(o, d)


def _marched_contracted(m, rays):
    """What the contracted marcher feeds: march, march_terminated,
    render_terminated and the model's paths."""
    o, d, near, far = normalise_rays(rays, m.box)
    sp = ray_spacing(o, d, q=m.step * m.sampling.contraction_steps)
    density, field = m._contracted_density, m._contracted_field
    p = march(o, d, near, far, m.grid, m.step, torch.Generator().manual_seed(2), True, sp)
    q = march_terminated(
        o,
        d,
        near,
        far,
        m.grid,
        m.step,
        torch.Generator().manual_seed(2),
        True,
        density,
        1e-4,
        spacing=sp,
    )
    with torch.no_grad():
        r = render_terminated(o, d, near, far, m.grid, m.step, field, 1e-4, spacing=sp)
    train = m(rays, torch.Generator().manual_seed(4), train=True).fine
    with torch.no_grad():
        render = m(rays).fine
    return [
        *p,
        *q,
        *r,
        train.rgb,
        train.opacity,
        train.depth,
        render.rgb,
        render.opacity,
        render.depth,
    ]


@needs_marcher
def test_contracted_model_results_are_unchanged_by_the_kernel(monkeypatch):
    m, rays = _contracted_scene_model()
    calls = []
    real = kernels.march_range_contracted
    monkeypatch.setattr(kernels, "march_range_contracted", lambda *a: calls.append(1) or real(*a))
    with_kernel = _marched_contracted(m, rays)
    assert len(calls) > 5 and len(with_kernel[0]) > 0 and 0 < m.grid.occupied_fraction() < 0.6
    n_calls = len(calls)
    monkeypatch.setattr(kernels, "march_available", lambda device: False)
    fallback = _marched_contracted(m, rays)
    assert len(calls) == n_calls
    for a, b in zip(with_kernel, fallback, strict=True):
        assert a == b if isinstance(a, int) else torch.equal(a, b)
