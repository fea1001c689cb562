"""The quadrature: closed forms, a float64 reference from the equations, and the extremes;
dense rays and packed samples (``ray_ids``)."""

from __future__ import annotations

import doctest
import math

import pytest
import torch

from nerf.components import volume
from nerf.components.volume import (
    SIGMA_MAX,
    accumulate_along_rays,
    composite,
    composite_packed,
    intervals_from_samples,
    optical_depth,
    packed_exclusive_sum,
    packed_transmittance,
    safe_div,
    weights_from_density,
    weights_from_density_packed,
)

torch.manual_seed(0)


def sorted_samples(n_rays, n, near, far, dtype=torch.float64):
    t = torch.sort(torch.rand(n_rays, n, dtype=dtype), -1).values * (far - near) + near
    return t, torch.full((n_rays, 1), near, dtype=dtype), torch.full((n_rays, 1), far, dtype=dtype)


def test_hand_worked_values():
    sigma = torch.tensor([[0.0, 1.0, 1.0]])
    starts, ends = torch.tensor([[0.0, 1.0, 2.0]]), torch.tensor([[1.0, 2.0, 3.0]])
    w = weights_from_density(sigma, starts, ends)
    e = math.exp(-1)
    torch.testing.assert_close(w.transmittance, torch.tensor([[1.0, 1.0, e]]))
    torch.testing.assert_close(w.weights, torch.tensor([[0.0, 1 - e, e * (1 - e)]]))


def assert_transmits_beer_lambert(transmitted, rays: int, sigma: float, length: float) -> None:
    """``transmitted`` holds ``rays`` rays through a homogeneous medium ``sigma`` over ``length``:
    each transmits exp(-sigma length), to float64 rounding."""
    torch.testing.assert_close(
        transmitted,
        torch.full((rays,), math.exp(-sigma * length), dtype=torch.float64),
        rtol=1e-10,
        atol=1e-12,
    )


@pytest.mark.parametrize("n", [1, 2, 7, 64, 333])
@pytest.mark.parametrize("sigma", [0.0, 0.3, 2.0, 40.0])
def test_homogeneous_medium_transmittance_any_sample_count(n, sigma):
    near, far = 0.7, 3.1
    t, tn, tf = sorted_samples(5, n, near, far)
    starts, ends = intervals_from_samples(t, tn, tf)
    torch.testing.assert_close(starts[:, 0:1], tn)
    torch.testing.assert_close(ends[:, -1:], tf)
    w = weights_from_density(torch.full_like(t, sigma), starts, ends)
    assert_transmits_beer_lambert(1.0 - w.weights.sum(-1), 5, sigma, far - near)


def test_expected_depth_of_constant_density_closed_form():
    # Unnormalised expected depth of constant sigma on [a, b]:
    #   int_a^b t sigma exp(-sigma (t - a)) dt = (a + 1/s) - (b + 1/s) exp(-s (b - a))
    a, b, s, n = 1.0, 4.0, 0.8, 4096
    t = torch.linspace(a, b, n + 1, dtype=torch.float64)
    t = (0.5 * (t[1:] + t[:-1]))[None]
    starts, ends = intervals_from_samples(
        t, torch.tensor([[a]], dtype=torch.float64), torch.tensor([[b]], dtype=torch.float64)
    )
    w = weights_from_density(torch.full_like(t, s), starts, ends).weights
    c = composite(w, torch.zeros(*t.shape, 3, dtype=torch.float64), t, None)
    expected = (a + 1 / s) - (b + 1 / s) * math.exp(-s * (b - a))
    assert c.depth_unnormalised.item() == pytest.approx(expected, rel=1e-6)
    assert c.depth.item() == pytest.approx(expected / (1 - math.exp(-s * (b - a))), rel=1e-6)


def test_step_density_puts_depth_at_the_step():
    n, step = 256, 2.345
    t, tn, tf = sorted_samples(3, n, 1.0, 4.0)
    sigma = torch.where(
        t >= step, torch.tensor(1e4, dtype=t.dtype), torch.tensor(0.0, dtype=t.dtype)
    )
    starts, ends = intervals_from_samples(t, tn, tf)
    w = weights_from_density(sigma, starts, ends).weights
    c = composite(w, torch.zeros(*t.shape, 3, dtype=t.dtype), t, None)
    spacing = (t[:, 1:] - t[:, :-1]).max()
    assert torch.all((c.depth - step).abs() <= spacing)
    torch.testing.assert_close(c.opacity, torch.ones_like(c.opacity))


def reference_weights(sigma, starts, ends):
    """float64, straight from Eq. 3 with explicit loops."""
    n_rays, n = sigma.shape
    out = torch.zeros_like(sigma)
    for r in range(n_rays):
        acc = torch.zeros((), dtype=torch.float64)
        for i in range(n):
            delta = ends[r, i] - starts[r, i]
            t_i = torch.exp(-acc)
            out[r, i] = t_i * (1 - torch.exp(-sigma[r, i] * delta))
            acc = acc + sigma[r, i] * delta
    return out


def test_fast_path_matches_float64_reference_values_and_gradients():
    t, tn, tf = sorted_samples(4, 16, 0.5, 3.0)
    starts, ends = intervals_from_samples(t, tn, tf)
    sigma = (torch.rand_like(t) * 3).requires_grad_()
    rgb = torch.rand(*t.shape, 3, dtype=torch.float64)
    cot = torch.randn(4, 3, dtype=torch.float64)
    fast = weights_from_density(sigma, starts, ends).weights
    ref = reference_weights(sigma, starts, ends)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-14)
    (g_fast,) = torch.autograd.grad(((fast[..., None] * rgb).sum(-2) * cot).sum(), sigma)
    (g_ref,) = torch.autograd.grad(((ref[..., None] * rgb).sum(-2) * cot).sum(), sigma)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-12)


def test_gradcheck_float64():
    t, tn, tf = sorted_samples(2, 6, 0.0, 1.0)
    starts, ends = intervals_from_samples(t, tn, tf)
    sigma = (torch.rand_like(t) * 2).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda s: weights_from_density(s, starts, ends).weights, (sigma,)
    )


SIGMAS = [0.0, 1e-8, 1e3, 1e10, 1e30, float("inf")]
DELTAS = [0.0, 1e-12, 1e6]


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize("delta", DELTAS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extremes_are_finite_bounded_and_differentiable(sigma, delta, dtype):
    n = 12
    starts = torch.arange(n, dtype=dtype)[None] * delta
    ends = starts + delta
    s = torch.full((1, n), sigma, dtype=dtype, requires_grad=True)
    rgb = torch.rand(1, n, 3, dtype=dtype, requires_grad=True)
    w = weights_from_density(s, starts, ends)
    assert torch.isfinite(w.weights).all() and torch.isfinite(w.transmittance).all()
    assert (w.weights >= 0).all() and (w.weights <= 1).all()
    assert w.weights.sum() <= 1 + 1e-6
    c = composite(w.weights, rgb, (starts + ends) / 2, torch.ones(3, dtype=dtype))
    assert torch.isfinite(c.rgb).all() and torch.isfinite(c.depth).all()
    (c.rgb.sum() + c.depth.sum()).backward()
    assert torch.isfinite(s.grad).all() and torch.isfinite(rgb.grad).all()


def test_near_equals_far_renders_background():
    t = torch.full((3, 8), 2.0)
    near = far = torch.full((3, 1), 2.0)
    starts, ends = intervals_from_samples(t, near, far)
    sigma = torch.full_like(t, 1e5, requires_grad=True)
    w = weights_from_density(sigma, starts, ends)
    c = composite(w.weights, torch.rand(3, 8, 3), t, torch.tensor([1.0, 0.5, 0.0]))
    torch.testing.assert_close(c.rgb, torch.tensor([[1.0, 0.5, 0.0]] * 3))
    assert (c.opacity == 0).all() and (c.depth == 0).all()
    c.rgb.sum().backward()
    assert torch.isfinite(sigma.grad).all()


def test_guards():
    assert optical_depth(torch.tensor([float("inf")]), torch.tensor([0.0])).item() == 0.0
    assert optical_depth(torch.tensor([float("nan")]), torch.tensor([1.0])).item() == 0.0
    assert optical_depth(torch.tensor([-3.0]), torch.tensor([1.0])).item() == 0.0
    assert optical_depth(torch.tensor([1e40]), torch.tensor([1.0])).item() == pytest.approx(
        SIGMA_MAX
    )
    x = torch.tensor([1.0, 2.0], requires_grad=True)
    y = safe_div(x, torch.tensor([0.0, 4.0]))
    y.sum().backward()
    assert y.tolist() == [0.0, 0.5] and torch.isfinite(x.grad).all()


def test_docstring_examples():
    assert doctest.testmod(volume).failed == 0


# --------------------------------------------------------------------------------------------
# Packed samples


def packed_rays(counts, near=0.5, far=3.0, dtype=torch.float64, generator=None):
    """Packed samples of rays with ``counts`` samples each: ``(ray_ids, t, starts, ends)``,
    intervals tiling ``[near, far]`` per ray as :func:`intervals_from_samples` makes them."""
    ids, ts, ss, es = [], [], [], []
    for r, c in enumerate(counts):
        if c == 0:
            continue
        t = (
            torch.sort(torch.rand(1, c, dtype=dtype, generator=generator), -1).values * (far - near)
            + near
        )
        s_, e_ = intervals_from_samples(
            t, torch.full((1, 1), near, dtype=dtype), torch.full((1, 1), far, dtype=dtype)
        )
        ids.append(torch.full((c,), r))
        ts.append(t[0])
        ss.append(s_[0])
        es.append(e_[0])
    if not ids:
        e = torch.zeros(0, dtype=dtype)
        return torch.zeros(0, dtype=torch.long), e, e, e
    return torch.cat(ids), torch.cat(ts), torch.cat(ss), torch.cat(es)


def reference_weights_packed(sigma, delta, ray_ids):
    """float64, straight from Eq. 3 with an explicit loop over the flat list
    (restarting at each new ray)."""
    out = torch.zeros_like(sigma)
    acc = torch.zeros((), dtype=torch.float64)
    for i in range(len(sigma)):
        if i == 0 or ray_ids[i] != ray_ids[i - 1]:
            acc = torch.zeros((), dtype=torch.float64)
        out[i] = torch.exp(-acc) * (1 - torch.exp(-sigma[i] * delta[i]))
        acc = acc + sigma[i] * delta[i]
    return out


COUNTS = [3, 0, 7, 1, 5, 0]  # rays 1 and 5 have no samples


def test_packed_hand_worked_values():
    w = weights_from_density_packed(
        torch.tensor([0.0, 1.0, 1.0, 2.0]), torch.ones(4), torch.tensor([0, 0, 0, 2])
    )
    e = math.exp(-1)
    # transmittance: ray 0 [1.0, 1.0, 0.368]; ray 2 starts again at 1.0
    torch.testing.assert_close(w.transmittance, torch.tensor([1.0, 1.0, e, 1.0]))
    torch.testing.assert_close(w.weights, torch.tensor([0.0, 1 - e, e * (1 - e), 1 - e**2]))
    opacity = accumulate_along_rays(w.weights, torch.tensor([0, 0, 0, 2]), 3)
    torch.testing.assert_close(opacity, torch.tensor([[1 - e**2], [0.0], [1 - e**2]]))


def test_packed_transmittance_matches_dense():
    g = torch.Generator().manual_seed(0)
    counts = [3, 0, 7, 1, 5]
    ray_ids = torch.cat([torch.full((c,), i) for i, c in enumerate(counts)])
    tau = torch.rand(len(ray_ids), generator=g) * 2
    t = packed_transmittance(tau, ray_ids)
    k = 0
    for c in counts:
        seg = tau[k : k + c]
        expect = torch.exp(-(torch.cumsum(seg, 0) - seg))
        torch.testing.assert_close(t[k : k + c], expect)
        k += c


def test_packed_matches_float64_loop_reference_values_and_gradients():
    g = torch.Generator().manual_seed(1)
    ray_ids, t, starts, ends = packed_rays(COUNTS, generator=g)
    sigma = (torch.rand(len(t), dtype=torch.float64, generator=g) * 3).requires_grad_()
    rgb = torch.rand(len(t), 3, dtype=torch.float64, generator=g)
    cot = torch.randn(len(COUNTS), 3, dtype=torch.float64, generator=g)
    fast = weights_from_density_packed(sigma, ends - starts, ray_ids).weights
    ref = reference_weights_packed(sigma, ends - starts, ray_ids)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-14)
    (g_fast,) = torch.autograd.grad(
        (accumulate_along_rays(fast, ray_ids, len(COUNTS), rgb) * cot).sum(), sigma
    )
    (g_ref,) = torch.autograd.grad(
        (accumulate_along_rays(ref, ray_ids, len(COUNTS), rgb) * cot).sum(), sigma
    )
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-12)


def test_packed_gradcheck_float64():
    g = torch.Generator().manual_seed(2)
    ray_ids, t, starts, ends = packed_rays([2, 0, 4, 1], 0.0, 1.0, generator=g)
    sigma = (torch.rand(len(t), dtype=torch.float64, generator=g) * 2).requires_grad_()
    rgb = torch.rand(len(t), 3, dtype=torch.float64, generator=g).requires_grad_()
    bg = torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64)

    def render(s, c):
        w = weights_from_density_packed(s, ends - starts, ray_ids).weights
        return tuple(composite_packed(w, c, t, ray_ids, 4, bg))

    assert torch.autograd.gradcheck(render, (sigma, rgb))


@pytest.mark.parametrize("pad", ["zero density", "zero length"])
def test_packed_equals_dense_for_padded_rays(pad):
    """Rays padded to equal length (padding that absorbs nothing) give the dense result."""
    g = torch.Generator().manual_seed(3)
    ray_ids, t, starts, ends = packed_rays(COUNTS, generator=g)
    sigma = torch.rand(len(t), dtype=torch.float64, generator=g) * 4
    rgb = torch.rand(len(t), 3, dtype=torch.float64, generator=g)
    n, width = len(COUNTS), max(COUNTS)
    # Dense copies: each ray's samples first, then padding at the far end.
    d_sigma = torch.zeros(n, width, dtype=torch.float64)
    d_t, d_s, d_e = (torch.full((n, width), 3.0, dtype=torch.float64) for _ in range(3))
    d_rgb = torch.zeros(n, width, 3, dtype=torch.float64)
    slot = torch.cat([torch.arange(c) for c in COUNTS])
    d_sigma[ray_ids, slot], d_t[ray_ids, slot], d_rgb[ray_ids, slot] = sigma, t, rgb
    d_s[ray_ids, slot], d_e[ray_ids, slot] = starts, ends
    padding = torch.ones(n, width, dtype=torch.bool)
    padding[ray_ids, slot] = False
    if pad == "zero density":  # padding intervals of a real length, without density
        d_s[padding] = 2.0
    else:  # padding intervals of zero length, with density
        d_sigma[padding] = 5.0
    bg = torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64)
    dense_w = weights_from_density(d_sigma, d_s, d_e)
    packed_w = weights_from_density_packed(sigma, ends - starts, ray_ids)
    torch.testing.assert_close(
        packed_w.weights, dense_w.weights[ray_ids, slot], rtol=1e-12, atol=1e-14
    )
    torch.testing.assert_close(
        packed_w.transmittance, dense_w.transmittance[ray_ids, slot], rtol=1e-12, atol=1e-14
    )
    dense = composite(dense_w.weights, d_rgb, d_t, bg)
    packed = composite_packed(packed_w.weights, rgb, t, ray_ids, n, bg)
    for a, b in zip(packed, dense):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_empty_rays_render_the_background():
    g = torch.Generator().manual_seed(4)
    ray_ids, t, starts, ends = packed_rays([0, 4, 0], generator=g)
    sigma = torch.full((len(t),), 1e3, dtype=torch.float64, requires_grad=True)
    rgb = torch.rand(len(t), 3, dtype=torch.float64, generator=g)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    w = weights_from_density_packed(sigma, ends - starts, ray_ids)
    c = composite_packed(w.weights, rgb, t, ray_ids, 3, bg)
    for r in (0, 2):
        torch.testing.assert_close(c.rgb[r], bg)
        assert c.opacity[r].item() == 0.0 and c.depth[r].item() == 0.0
    assert c.opacity[1].item() == pytest.approx(1.0)
    (c.rgb.sum() + c.depth.sum()).backward()
    assert torch.isfinite(sigma.grad).all()
    # No samples at all: every ray is the background, and nothing is NaN.
    e = torch.zeros(0, dtype=torch.float64)
    none = weights_from_density_packed(e, e, torch.zeros(0, dtype=torch.long))
    assert none.weights.shape == (0,)
    c = composite_packed(
        none.weights,
        torch.zeros(0, 3, dtype=torch.float64),
        e,
        torch.zeros(0, dtype=torch.long),
        2,
        bg,
    )
    torch.testing.assert_close(c.rgb, bg.expand(2, 3))
    assert (c.opacity == 0).all() and (c.depth == 0).all()


@pytest.mark.parametrize("n", [1, 2, 7, 64, 333])
def test_packed_homogeneous_medium_transmits_exp_minus_sigma_length(n):
    g = torch.Generator().manual_seed(n)
    sigma0, near, far = 0.8, 0.7, 3.1
    ray_ids, t, starts, ends = packed_rays([n, 1, n], near, far, generator=g)
    w = weights_from_density_packed(torch.full_like(t, sigma0), ends - starts, ray_ids)
    transmitted = 1.0 - accumulate_along_rays(w.weights, ray_ids, 3)[:, 0]
    assert_transmits_beer_lambert(transmitted, 3, sigma0, far - near)


def test_segments_carry_the_optical_depth_in_front():
    """Marching a ray in two segments with ``tau_before`` equals one pass over all its samples."""
    g = torch.Generator().manual_seed(5)
    ray_ids, t, starts, ends = packed_rays([6, 5], generator=g)
    sigma = torch.rand(len(t), dtype=torch.float64, generator=g) * 3
    delta = ends - starts
    whole = weights_from_density_packed(sigma, delta, ray_ids)
    first = torch.tensor([0, 1, 2, 6, 7])  # the first samples of each ray
    rest = torch.tensor([3, 4, 5, 8, 9, 10])
    a = weights_from_density_packed(sigma[first], delta[first], ray_ids[first])
    before = accumulate_along_rays(a.optical_depth, ray_ids[first], 2)[:, 0]
    b = weights_from_density_packed(sigma[rest], delta[rest], ray_ids[rest], tau_before=before)
    torch.testing.assert_close(
        torch.cat([a.weights[:3], b.weights[:3], a.weights[3:], b.weights[3:]]), whole.weights
    )


def test_packed_exclusive_sum_restarts_at_each_ray():
    x = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0, 5.0])
    torch.testing.assert_close(
        packed_exclusive_sum(x, torch.tensor([0, 0, 0, 2, 2, 3])),
        torch.tensor([0.0, 1.0, 3.0, 0.0, 10.0, 0.0], dtype=torch.float64),
    )


SCALES = [1e-6, 1e-4, 1e-2, 1.0, 1e2, 1e4, 1e6]


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_packed_densities_from_1e_minus_6_to_1e6_are_finite(scale, dtype):
    g = torch.Generator().manual_seed(6)
    ray_ids, t, starts, ends = packed_rays([9, 0, 4, 16], dtype=dtype, generator=g)
    sigma = (torch.rand(len(t), dtype=dtype, generator=g) * scale).requires_grad_()
    rgb = torch.rand(len(t), 3, dtype=dtype, generator=g, requires_grad=True)
    w = weights_from_density_packed(sigma, ends - starts, ray_ids)
    for x in w:
        assert torch.isfinite(x).all()
    assert (w.weights >= 0).all() and (w.weights <= 1).all()
    assert (accumulate_along_rays(w.weights, ray_ids, 4) <= 1 + 1e-6).all()
    c = composite_packed(w.weights, rgb, t, ray_ids, 4, torch.ones(3, dtype=dtype))
    assert all(torch.isfinite(x).all() for x in c)
    (c.rgb.sum() + c.depth.sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


def _distortion_brute_force(w, s, ds, ray_ids, n_rays):
    out = torch.zeros(n_rays, dtype=w.dtype)
    for r in range(n_rays):
        m = ray_ids == r
        wr, sr = w[m], s[m]
        out[r] = (wr[:, None] * wr[None, :] * (sr[:, None] - sr[None, :]).abs()).sum() + (
            wr.square() * ds[m]
        ).sum() / 3
    return out


def test_distortion_loss_matches_the_double_sum_and_its_gradient():
    from nerf.components.volume import distortion_loss_packed

    g = torch.Generator().manual_seed(0)
    ray_ids = torch.tensor([0, 0, 0, 0, 2, 2, 3])  # ray 1 has no samples
    s = torch.tensor([0.1, 0.3, 0.35, 0.9, 0.0, 2.0, 1.0], dtype=torch.float64)
    ds = torch.rand(7, generator=g, dtype=torch.float64) * 0.1
    w = torch.rand(7, generator=g, dtype=torch.float64).requires_grad_()
    got = distortion_loss_packed(w, s, ds, ray_ids, 4)
    want = _distortion_brute_force(w, s, ds, ray_ids, 4)
    assert torch.allclose(got, want, atol=1e-12)
    assert got[1] == 0
    assert torch.autograd.gradcheck(lambda w: distortion_loss_packed(w, s, ds, ray_ids, 4), (w,))


def test_distortion_loss_prefers_one_surface_to_fog():
    from nerf.components.volume import distortion_loss_packed

    s = torch.linspace(0.0, 1.0, 64)
    ds = torch.full((64,), 1.0 / 64)
    ids = torch.zeros(64, dtype=torch.long)
    fog = torch.full((64,), 0.9 / 64)  # the same opacity spread along the ray
    surface = torch.zeros(64)
    surface[32] = 0.9
    # a surface: only its own interval's term, 0.81 / 3 / 64;
    # fog: ~ 0.81 / 3 (mean |s_i - s_j| of a uniform)
    assert distortion_loss_packed(surface, s, ds, ids, 1).item() == pytest.approx(
        0.81 / 3 / 64, rel=1e-5
    )
    assert (
        distortion_loss_packed(fog, s, ds, ids, 1).item()
        > 50 * distortion_loss_packed(surface, s, ds, ids, 1).item()
    )
