"""The quadrature: closed forms, a float64 reference from the equations, and the extremes."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.volume import (
    SIGMA_MAX,
    composite,
    intervals_from_samples,
    optical_depth,
    safe_div,
    weights_from_alpha,
    weights_from_density,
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


@pytest.mark.parametrize("n", [1, 2, 7, 64, 333])
@pytest.mark.parametrize("sigma", [0.0, 0.3, 2.0, 40.0])
def test_homogeneous_medium_transmittance_any_sample_count(n, sigma):
    near, far = 0.7, 3.1
    t, tn, tf = sorted_samples(5, n, near, far)
    starts, ends = intervals_from_samples(t, tn, tf)
    torch.testing.assert_close(starts[:, 0:1], tn)
    torch.testing.assert_close(ends[:, -1:], tf)
    w = weights_from_density(torch.full_like(t, sigma), starts, ends)
    transmitted = 1.0 - w.weights.sum(-1)
    torch.testing.assert_close(transmitted, torch.full((5,), math.exp(-sigma * (far - near)), dtype=torch.float64),
                               rtol=1e-10, atol=1e-12)


def test_expected_depth_of_constant_density_closed_form():
    # Unnormalised expected depth of constant sigma on [a, b]:
    #   int_a^b t sigma exp(-sigma (t - a)) dt = (a + 1/s) - (b + 1/s) exp(-s (b - a))
    a, b, s, n = 1.0, 4.0, 0.8, 4096
    t = torch.linspace(a, b, n + 1, dtype=torch.float64)
    t = (0.5 * (t[1:] + t[:-1]))[None]
    starts, ends = intervals_from_samples(t, torch.tensor([[a]], dtype=torch.float64), torch.tensor([[b]], dtype=torch.float64))
    w = weights_from_density(torch.full_like(t, s), starts, ends).weights
    c = composite(w, torch.zeros(*t.shape, 3, dtype=torch.float64), t, None)
    expected = (a + 1 / s) - (b + 1 / s) * math.exp(-s * (b - a))
    assert c.depth_unnormalised.item() == pytest.approx(expected, rel=1e-6)
    assert c.depth.item() == pytest.approx(expected / (1 - math.exp(-s * (b - a))), rel=1e-6)


def test_step_density_puts_depth_at_the_step():
    n, step = 256, 2.345
    t, tn, tf = sorted_samples(3, n, 1.0, 4.0)
    sigma = torch.where(t >= step, torch.tensor(1e4, dtype=t.dtype), torch.tensor(0.0, dtype=t.dtype))
    starts, ends = intervals_from_samples(t, tn, tf)
    w = weights_from_density(sigma, starts, ends).weights
    c = composite(w, torch.zeros(*t.shape, 3, dtype=t.dtype), t, None)
    spacing = (t[:, 1:] - t[:, :-1]).max()
    assert torch.all((c.depth - step).abs() <= spacing)
    torch.testing.assert_close(c.opacity, torch.ones_like(c.opacity))


def test_weights_from_density_equal_weights_from_alpha():
    t, tn, tf = sorted_samples(8, 50, 0.0, 2.0)
    sigma = torch.rand_like(t) * 5
    starts, ends = intervals_from_samples(t, tn, tf)
    a = weights_from_density(sigma, starts, ends)
    b = weights_from_alpha(1 - torch.exp(-sigma * (ends - starts)))
    torch.testing.assert_close(a.weights, b.weights, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(a.transmittance, b.transmittance, rtol=1e-9, atol=1e-12)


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
    g_fast, = torch.autograd.grad(((fast[..., None] * rgb).sum(-2) * cot).sum(), sigma)
    g_ref, = torch.autograd.grad(((ref[..., None] * rgb).sum(-2) * cot).sum(), sigma)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-12)


def test_gradcheck_float64():
    t, tn, tf = sorted_samples(2, 6, 0.0, 1.0)
    starts, ends = intervals_from_samples(t, tn, tf)
    sigma = (torch.rand_like(t) * 2).requires_grad_()
    assert torch.autograd.gradcheck(lambda s: weights_from_density(s, starts, ends).weights, (sigma,))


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


def test_opaque_alpha_blocks_everything_behind():
    w = weights_from_alpha(torch.tensor([[0.2, 1.0, 0.5]]))
    torch.testing.assert_close(w.weights, torch.tensor([[0.2, 0.8, 0.0]]))


def test_guards():
    assert optical_depth(torch.tensor([float("inf")]), torch.tensor([0.0])).item() == 0.0
    assert optical_depth(torch.tensor([float("nan")]), torch.tensor([1.0])).item() == 0.0
    assert optical_depth(torch.tensor([-3.0]), torch.tensor([1.0])).item() == 0.0
    assert optical_depth(torch.tensor([1e40]), torch.tensor([1.0])).item() == pytest.approx(SIGMA_MAX)
    x = torch.tensor([1.0, 2.0], requires_grad=True)
    y = safe_div(x, torch.tensor([0.0, 4.0]))
    y.sum().backward()
    assert y.tolist() == [0.0, 0.5] and torch.isfinite(x.grad).all()
