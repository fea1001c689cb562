"""The blocked tiny MLP equals nn.Sequential: values at every block edge;
gradients as autograd gives them."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from nerf.components import tinymlp


def _stack(dims, seed=0):
    torch.manual_seed(seed)
    layers = []
    for k, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if k < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


@pytest.mark.parametrize("dims", [(24, 32, 16), (31, 32, 32, 3), (15, 32, 3)])
@pytest.mark.parametrize("n,block", [(1000, 128), (1000, 1000), (1001, 100), (7, 64), (0, 16)])
def test_blocked_values_equal_the_sequential(dims, n, block):
    m = _stack(dims)
    x = torch.randn(n, dims[0], generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(tinymlp.mlp(m, x, block=block), m(x), atol=1e-5, rtol=1e-5)


def test_with_gradients_it_is_the_module_itself():
    m = _stack((8, 16, 3))
    x = torch.randn(50, 8, requires_grad=True)
    tinymlp.mlp(m, x, block=7).sum().backward()
    ref = [x.grad.clone()] + [p.grad.clone() for p in m.parameters()]
    x.grad = None
    m.zero_grad()
    m(x).sum().backward()
    assert all(torch.equal(a, b) for a, b in zip(ref, [x.grad] + [p.grad for p in m.parameters()]))


def test_no_grad_and_frozen_inputs_take_the_inference_path():
    m = _stack((8, 16, 3))
    x = torch.randn(50, 8)
    with torch.no_grad():
        torch.testing.assert_close(tinymlp.mlp(m, x, block=7), m(x))
    m.requires_grad_(False)
    out = tinymlp.mlp(m, x, block=7)
    assert not out.requires_grad
    torch.testing.assert_close(out, m(x))


def test_other_modules_and_autocast_run_as_they_are():
    odd = nn.Sequential(nn.Linear(4, 4), nn.Sigmoid(), nn.Linear(4, 2))
    assert tinymlp.linear_relu_stack(odd) is None
    assert tinymlp.linear_relu_stack(nn.Sequential(nn.Linear(4, 4, bias=False))) is None
    assert tinymlp.linear_relu_stack(nn.Linear(4, 4)) is None
    x = torch.randn(5, 4)
    torch.testing.assert_close(tinymlp.mlp(odd, x), odd(x))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not tinymlp.blocked_applies(x)
    assert not tinymlp.blocked_applies(x.double())
