"""The differentiable sRGB encoding (nerf.colour) against the numpy reference the eval stage scores with."""

from __future__ import annotations

import doctest

import numpy as np
import torch

from nerf import colour
from nerf.colour import SRGB_KNEE, srgb_from_linear
from pipeline.core.imageio import srgb_from_linear as reference


def test_doctests():
    assert doctest.testmod(colour).failed == 0


def test_the_encoding_is_the_eval_stages_on_0_1():
    x = torch.linspace(0.0, 1.0, 10_001, dtype=torch.float64)
    assert np.abs(srgb_from_linear(x).numpy() - reference(x.numpy())).max() < 1e-12


def test_the_curve_is_continuous_at_its_knee_and_its_gradient_finite_everywhere():
    knee = torch.tensor([SRGB_KNEE * (1 - 1e-9), SRGB_KNEE * (1 + 1e-9)], dtype=torch.float64)
    lo, hi = srgb_from_linear(knee)
    assert abs(lo - hi) < 1e-7  # the standard curve itself jumps by ~3e-8 at its knee
    x = torch.tensor([-0.5, 0.0, SRGB_KNEE, 0.5, 1.0, 2.0], requires_grad=True)
    srgb_from_linear(x).sum().backward()
    assert torch.isfinite(x.grad).all() and (x.grad > 0).all()  # increasing: no flat clamp that stops learning
    assert x.grad[0] == x.grad[1] == torch.tensor(12.92)  # the linear segment goes on below 0
