"""The lat-long environment texture (nerf.components.background): where a direction lands, the seam,
the poles."""

from __future__ import annotations

import math

import torch

from nerf.components.background import BASE_ROWS, EnvironmentTexture


def _direction(phi: float, theta: float) -> torch.Tensor:
    return torch.tensor(
        [[math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)]]
    )


def _painted(level: int) -> tuple[EnvironmentTexture, int, int]:
    """A texture whose level ``level`` holds 0.1 x its column index (red), all else 0."""
    m = EnvironmentTexture(levels=level + 1)
    tex = m.levels[level]
    h, w = tex.shape[-2:]
    with torch.no_grad():
        tex[:, 0] = 0.1 * torch.arange(w, dtype=torch.float32)
    return m, h, w


def _red_logit(m: EnvironmentTexture, d: torch.Tensor) -> float:
    return torch.logit(m(d).double())[0, 0].item()


def test_a_texel_centre_reads_its_texel():
    m, h, w = _painted(2)
    assert (h, w) == (BASE_ROWS * 4, BASE_ROWS * 8)
    for col in (0, 5, w - 1):
        phi = (col + 0.5) / w * 2 * math.pi - math.pi
        theta = math.pi / 2 - (3 + 0.5) / h * math.pi
        assert abs(_red_logit(m, _direction(phi, theta)) - 0.1 * col) < 1e-4


def test_longitude_wraps_around_the_seam():
    m, _, w = _painted(1)
    # at phi = +-pi the direction lies halfway between the last column and the first:
    # the mean of both
    for phi in (math.pi - 1e-6, -math.pi + 1e-6):
        assert abs(_red_logit(m, _direction(phi, 0.0)) - 0.1 * (w - 1) / 2) < 1e-3


def test_the_poles_and_any_direction_give_a_finite_colour_and_gradient():
    m = EnvironmentTexture()
    d = torch.nn.functional.normalize(
        torch.randn(500, 3, generator=torch.Generator().manual_seed(0)), dim=-1
    )
    d = torch.cat([d, torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])])
    rgb = m(d)
    assert rgb.shape == (502, 3) and torch.isfinite(rgb).all()
    assert torch.allclose(
        rgb, torch.full_like(rgb, 0.5)
    )  # zeros everywhere: the sigmoid's midpoint
    rgb.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters())
