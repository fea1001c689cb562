"""Roofline bench: cost formulas by hand, the phased forward against the model's,
limits at tiny sizes."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from nerf.config import HashGridFieldConfig, SamplingConfig
from nerf.fields.hashgrid import FastField
from nerf.models.fast import FastModel
from pipeline.benchmarks import limits as R

TINY = HashGridFieldConfig(
    levels=2,
    features_per_level=2,
    log2_table_size=8,
    base_resolution=4,
    finest_resolution=8,
    hidden_width=8,
    sh_degree=2,
)
TINY_LIMITS = R.RooflineConfig(gemm_side=16, tiny_rows=64, copy_mb=1, gathers=256, repeats=1)


@pytest.mark.parametrize(
    "color_model,expected",
    [
        # joint: density 4->8->16; colour (15 + 2^2)=19->8->8->3: 2 * (32 + 128 + 152 + 64 + 24)
        ("joint", 2 * (4 * 8 + 8 * 16 + 19 * 8 + 8 * 8 + 8 * 3)),
        # residual: colour 15->8->8->3 plus residual 19->8->3
        ("residual", 2 * (4 * 8 + 8 * 16 + 15 * 8 + 8 * 8 + 8 * 3 + 19 * 8 + 8 * 3)),
    ],
)
def test_mlp_flops_of_a_tiny_field(color_model, expected):
    cfg = dataclasses.replace(TINY, color_model=color_model)
    cost = R.sample_cost(FastField(cfg, use_kernel=False))
    assert cost.mlp_flops_fwd == expected
    assert cost.mlp_flops_bwd == 2 * expected


def test_encoding_cost_formulas():
    # the fast preset: 12 levels x 8 corners x 2 features x 4 bytes
    assert R.encode_gathers_per_sample(12) == 96
    assert R.encode_bytes_per_sample(12, 2) == 768
    cost = R.sample_cost(FastField(TINY, use_kernel=False))
    assert (cost.encode_gathers, cost.encode_bytes, cost.encode_scatter_bytes) == (16, 128, 256)
    assert cost.encode_flops == 2 * (R.INTERP_FLOPS_PER_LEVEL + 32)
    assert cost.table_grad_bytes == 2 * 2**8 * 2 * 4


def _tiny_model() -> FastModel:
    torch.manual_seed(0)
    model = FastModel(
        TINY, SamplingConfig(march_steps=48, occupancy_resolution=8), R.BOX, (1.0, 1.0, 1.0)
    )
    R.occupy_sphere(model, 0.5)
    return model


def test_phased_forward_matches_the_model():
    model = _tiny_model()
    rays, _ = R.synthetic_rays(64)
    ref = model(rays, generator=torch.Generator().manual_seed(3), train=True)
    f = R.phased_forward(model, rays, torch.Generator().manual_seed(3), R.PhaseClock())
    assert f.n_samples > 0
    assert f.result.n_samples == pytest.approx(ref.n_samples)
    torch.testing.assert_close(f.result.fine.rgb, ref.fine.rgb)
    torch.testing.assert_close(f.result.fine.depth, ref.fine.depth)


def test_phased_step_times_every_phase():
    model = _tiny_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    rays, target = R.synthetic_rays(32)
    sec, f = R.phased_step(model, opt, rays, target, torch.Generator().manual_seed(0), 1e-2, "srgb")
    assert set(sec) == set(R.PHASES)
    assert all(s >= 0 for s in sec.values())
    assert f.candidates >= f.n_samples > 0


def _positive_finite(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


def test_limits_are_positive_and_finite():
    lim = R.measure_limits(TINY_LIMITS, table_rows=1024, features=2)
    values = [
        lim.gemm_square_fp32,
        lim.copy_bytes_per_s,
        lim.gathers_per_s,
        lim.gather_bytes_per_s,
        *lim.gemm_tiny_fp32.values(),
    ]
    if lim.gemm_tiny_bf16 is not None:
        values += [lim.gemm_square_bf16, *lim.gemm_tiny_bf16.values()]
    assert all(_positive_finite(v) for v in values), values
    assert _positive_finite(lim.mlp_flops_per_s)


def test_bf16_unsupported_does_not_crash(monkeypatch):
    monkeypatch.setattr(R, "resolve_precision", lambda *a: ("fp32", "auto: CPU has no bf16 units"))
    lim = R.measure_limits(TINY_LIMITS, table_rows=1024, features=2)
    assert lim.bf16.startswith("unsupported")
    assert lim.gemm_square_bf16 is None and lim.gemm_tiny_bf16 is None
    assert _positive_finite(lim.gemm_square_fp32)


def test_phase_limits_add_up():
    cost = R.sample_cost(FastField(TINY, use_kernel=False))
    lim = R.measure_limits(TINY_LIMITS, table_rows=1024, features=2)
    sec = R.phase_limit_seconds(cost, 1000.0, 4000.0, cost.n_params, lim)
    assert set(sec) == set(R.PHASES)
    assert sec["mlp"] == pytest.approx(1000.0 * cost.mlp_flops_fwd / lim.mlp_flops_per_s)
    assert sec["backward"] > 2 * sec["mlp"]
