"""The differentiable sRGB encoding (nerf.components.colour)
against the numpy reference the eval stage scores with."""

from __future__ import annotations

import doctest

import numpy as np
import torch

from nerf.components import colour
from nerf.components.colour import SRGB_KNEE, srgb_from_linear_tensor
from pipeline.core.imageio import srgb_from_linear as reference


def test_doctests():
    assert doctest.testmod(colour).failed == 0


def test_the_encoding_is_the_eval_stages_on_0_1():
    x = torch.linspace(0.0, 1.0, 10_001, dtype=torch.float64)
    assert np.abs(srgb_from_linear_tensor(x).numpy() - reference(x.numpy())).max() < 1e-12


def test_the_curve_is_continuous_at_its_knee_and_its_gradient_finite_everywhere():
    knee = torch.tensor([SRGB_KNEE * (1 - 1e-9), SRGB_KNEE * (1 + 1e-9)], dtype=torch.float64)
    lo, hi = srgb_from_linear_tensor(knee)
    assert abs(lo - hi) < 1e-7  # the standard curve itself jumps by ~3e-8 at its knee
    x = torch.tensor([-0.5, 0.0, SRGB_KNEE, 0.5, 1.0, 2.0], requires_grad=True)
    srgb_from_linear_tensor(x).sum().backward()
    assert (
        torch.isfinite(x.grad).all() and (x.grad > 0).all()
    )  # increasing: no flat clamp that stops learning
    assert x.grad[0] == x.grad[1] == torch.tensor(12.92)  # the linear segment goes on below 0


def test_the_opponent_basis_is_orthonormal_with_grey_on_the_luminance_axis():
    m = torch.tensor(colour.OPPONENT, dtype=torch.float64)
    assert torch.allclose(m @ m.T, torch.eye(3, dtype=torch.float64), atol=1e-15)
    grey = colour.opponent_from_rgb(torch.tensor([[0.3, 0.3, 0.3]], dtype=torch.float64))
    assert abs(grey[0, 0] - 0.3 * 3**0.5) < 1e-15 and grey[0, 1:].abs().max() < 1e-15
    x = torch.rand(100, 3, dtype=torch.float64)
    assert torch.allclose(colour.opponent_from_rgb(x) @ m, x, atol=1e-15)  # back to RGB


def test_the_chroma_weight_scales_only_the_chroma_of_the_residual():
    from nerf.engine.step import colour_loss

    target = torch.full((4, 3), 0.4)
    lum = target + 0.1  # a luminance-only residual: (0.1, 0.1, 0.1)
    chroma = target + torch.tensor([0.1, -0.1, 0.0])  # a chroma-only residual
    for space in ("linear", "srgb"):
        for w in (1.0, 4.0):
            assert torch.isclose(
                colour_loss(lum, target, space, w), colour_loss(lum, target, space)
            )
        assert torch.isclose(
            colour_loss(chroma, target, "linear", 4.0), 4 * colour_loss(chroma, target, "linear")
        )
    x = torch.rand(64, 3)
    assert torch.isclose(
        colour_loss(x, target[:1], "linear", 1.0), torch.mean((x - target[:1]) ** 2)
    )
