"""The fast field's tiny MLPs (``Linear -> ReLU -> ... -> Linear``), a block of rows at a time.

Without gradients :func:`mlp` runs the layers over blocks of :data:`BLOCK_ROWS` rows, so a block's
activations stay in cache from one layer to the next (docs/decisions.md#nerf-blocked-tiny-mlps).
With gradients it runs the module as it is (autograd's backward), and so it does for anything else:
another device, autocast, a dtype other than float32, a module that is not a Linear/ReLU stack.
Values equal ``nn.Sequential``'s up to float summation order
(tests/nerf/components/test_tinymlp.py).

Shapes: ``x [n, d_in]`` -> ``[n, d_out]``; each ``Linear`` has ``weight [d_out, d_in]`` and
``bias [d_out]``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

BLOCK_ROWS = 8192  # rows per block: a [8192, 32] fp32 activation is 1 MiB, within a core's L2


def linear_relu_stack(module: nn.Module) -> list[nn.Linear] | None:
    """The Linear layers of ``Sequential(Linear, ReLU, Linear, ..., Linear)`` (biases on), else
    ``None``."""
    if not isinstance(module, nn.Sequential) or len(module) % 2 == 0:
        return None
    layers = list(module)
    for k, m in enumerate(layers):
        want = nn.Linear if k % 2 == 0 else nn.ReLU
        if type(m) is not want or (want is nn.Linear and m.bias is None):
            return None
    return layers[0::2]


def _forward_block(x: Tensor, params: tuple[Tensor, ...]) -> Tensor:
    """The stack's output for one block of rows (``params``: weight, bias of each layer in turn)."""
    last = len(params) // 2 - 1
    for k in range(last + 1):
        x = torch.addmm(params[2 * k + 1], x, params[2 * k].t())
        if k < last:
            x = x.clamp_min_(0.0)
    return x


def blocked_applies(x: Tensor) -> bool:
    """Whether :func:`mlp` evaluates ``x`` block by block (CPU float32 without autocast)."""
    return (
        x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
    )


def mlp(module: nn.Module, x: Tensor, block: int = BLOCK_ROWS) -> Tensor:
    """``module(x)`` for a Linear/ReLU stack, a block of rows at a time (module docstring)."""
    layers = linear_relu_stack(module)
    if layers is None or not blocked_applies(x) or x.dim() != 2:
        return module(x)
    params = tuple(p for lin in layers for p in (lin.weight, lin.bias))
    if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in params)):
        # autograd's own backward (docs/decisions.md#nerf-blocked-tiny-mlps)
        return module(x)
    out = x.new_empty(x.shape[0], params[-2].shape[0])
    for i in range(0, x.shape[0], block):
        out[i : i + block] = _forward_block(x[i : i + block], params)
    return out
