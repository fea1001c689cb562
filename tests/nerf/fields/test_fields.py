import math

import pytest
import torch

from nerf.config import MlpFieldConfig
from nerf.fields.mlp import NerfMLP, encoded_size, positional_encoding
from pipeline.benchmarks.step_speed import StraightforwardMLP


def test_positional_encoding_layout_and_values():
    p = torch.tensor([[0.25, -0.5, 1.0]])
    e = positional_encoding(p, 2, include_input=True)
    assert e.shape == (1, 3 + 3 * 2 * 2)
    torch.testing.assert_close(e[0, :3], p[0])
    torch.testing.assert_close(e[0, 3:6], torch.sin(math.pi * p[0]))
    torch.testing.assert_close(e[0, 6:9], torch.cos(math.pi * p[0]))
    torch.testing.assert_close(e[0, 9:12], torch.sin(2 * math.pi * p[0]))
    assert positional_encoding(p, 10).shape[-1] == 63 == encoded_size(3, 10, True)
    assert positional_encoding(p, 4).shape[-1] == 27


@pytest.mark.parametrize("L", [1, 10, 15, 20])
def test_high_frequencies_stay_finite_in_float32(L):
    p = (torch.rand(256, 3) * 2 - 1).requires_grad_()
    e = positional_encoding(p, L)
    assert torch.isfinite(e).all() and e[:, 3:].abs().max() <= 1.0
    e.sum().backward()
    assert torch.isfinite(p.grad).all()


def test_paper_architecture():
    m = NerfMLP(MlpFieldConfig())
    assert len(m.trunk) == 8 and all(l.out_features == 256 for l in m.trunk)
    assert m.trunk[0].in_features == 63
    assert m.trunk[5].in_features == 256 + 63  # gamma(x) re-enters after the 5th layer's input
    assert m.color_hidden.in_features == 256 + 27 and m.color_hidden.out_features == 128
    out = m(torch.rand(10, 3), torch.nn.functional.normalize(torch.randn(10, 3), dim=-1))
    assert out.rgb.shape == (10, 3) and out.sigma.shape == (10, 1)
    assert (out.sigma >= 0).all() and (out.rgb >= 0).all() and (out.rgb <= 1).all()


def test_no_view_dependence_ignores_direction():
    m = NerfMLP(MlpFieldConfig(view_dependence=False, depth=2, width=32))
    x = torch.rand(5, 3)
    a = m(x, torch.tensor([[1.0, 0, 0]]).expand(5, 3))
    b = m(x, torch.tensor([[0.0, 0, 1]]).expand(5, 3))
    torch.testing.assert_close(a.rgb, b.rgb)
    v = NerfMLP(MlpFieldConfig(depth=2, width=32))
    a, b = (
        v(x, torch.tensor([[1.0, 0, 0]]).expand(5, 3)),
        v(x, torch.tensor([[0.0, 0, 1]]).expand(5, 3)),
    )
    assert not torch.allclose(a.rgb, b.rgb)
    torch.testing.assert_close(a.sigma, b.sigma)  # density never depends on direction


def test_no_positional_encoding_takes_raw_coordinates():
    m = NerfMLP(MlpFieldConfig(positional_encoding=False, depth=3, width=16, skips=(1,)))
    assert m.trunk[0].in_features == 3 and m.color_hidden.in_features == 16 + 3
    assert m(torch.rand(4, 3), torch.rand(4, 3)).rgb.shape == (4, 3)


@pytest.mark.parametrize("activation", ["relu", "softplus"])
def test_density_activation_is_the_one_configured(activation):
    """sigma = relu(raw) exactly (zero, with zero gradient, where raw < 0),
    or softplus(raw - 1) > 0."""
    torch.manual_seed(0)
    m = NerfMLP(MlpFieldConfig(density_activation=activation, depth=2, width=16))
    raw = []
    m.sigma_head.register_forward_hook(lambda mod, inp, out: raw.append(out.detach()))
    x = torch.rand(200, 3) * 2 - 1
    sigma = m(x, torch.rand(200, 3)).sigma
    expect = (
        torch.relu(raw[0]) if activation == "relu" else torch.nn.functional.softplus(raw[0] - 1.0)
    )
    torch.testing.assert_close(sigma, expect)
    with torch.no_grad():
        m.sigma_head.bias.fill_(-50.0)  # every raw density far below zero
    sigma = m(x, torch.rand(200, 3)).sigma
    if activation == "relu":
        assert (sigma == 0).all()  # softplus would still be positive here
    else:
        assert (sigma > 0).all() and (sigma < 1e-20).all()


@pytest.mark.parametrize("skips", [(4,), (1, 3), (7,)])
def test_fast_field_equals_straightforward_transcription(skips):
    """The optimised forward (split skip matmul, in-place ReLU) computes the paper's MLP exactly."""

    cfg = MlpFieldConfig(depth=8, width=32, skips=skips, color_width=16)
    torch.manual_seed(0)
    fast = NerfMLP(cfg).double()
    ref = StraightforwardMLP(cfg).double()
    ref.load_state_dict(fast.state_dict())
    x = torch.rand(20, 3, dtype=torch.float64, requires_grad=True)
    d = torch.nn.functional.normalize(torch.randn(20, 3, dtype=torch.float64), dim=-1)
    a, b = fast(x, d), ref(x, d)
    torch.testing.assert_close(a.rgb, b.rgb)
    torch.testing.assert_close(a.sigma, b.sigma)
    cot = torch.randn(20, 3, dtype=torch.float32)
    ga = torch.autograd.grad((a.rgb * cot).sum() + a.sigma.sum(), [x] + list(fast.parameters()))
    gb = torch.autograd.grad((b.rgb * cot).sum() + b.sigma.sum(), [x] + list(ref.parameters()))
    for u, v in zip(ga, gb):
        torch.testing.assert_close(u, v)
