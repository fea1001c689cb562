"""How far the fast field's training step is from this machine's limits (``nerflab roofline``).

Three parts, one invocation, the same threads (``torch.get_num_threads()``); entry :func:`measure`:
  * **limits**, measured with torch (the median of several timed repeats after one warm-up):
    fp32 GEMM FLOP/s for a large square matrix and for the tiny-MLP shapes the field runs
    (``[M, 32] @ [32, 32]``, ``[M, 32] @ [32, 16]``), the same in bf16 where the CPU has bf16
    units (else ``"unsupported"``), streaming bandwidth (a large copy: bytes read + written per
    second) and random-gather throughput (rows of a ``[2^17, 2]`` fp32 table, one hash level);
  * **cost per sample** of the fast field, from its modules and config (:func:`sample_cost`);
  * **per-phase timing** of real training steps of the ``fast`` preset's
    :class:`~nerf.models.fast.FastModel` on synthetic rays into an object-like occupancy grid (a
    sphere of radius 0.5), each phase against its time at its limit (:func:`phase_limit_seconds`).

Conventions (what "the limit" of each phase means; every estimate is a lower bound on time):
  * FLOPs: ``2 * in * out`` per ``nn.Linear`` per sample (bias, activations not counted);
    backward = 2x forward (one GEMM for the input gradient, one for the weight gradient).
  * MLP phases run at the tiny-shape fp32 GEMM rate (``[M, 32] @ [32, 32]``; fp32 training).
  * Hash encoding: ``levels * 8`` corner gathers of ``F`` floats per sample at the measured gather
    rate; interpolation FLOPs (:data:`INTERP_FLOPS_PER_LEVEL`) are reported, not charged. Backward:
    one scatter-add per corner (a read-modify-write at the gather rate) plus zeroing the
    ``[L, T, F]`` table gradient (bandwidth).
  * March and composite: bytes at the streaming bandwidth (:data:`MARCH_BYTES_PER_CANDIDATE`,
    :data:`COMPOSITE_BYTES_PER_SAMPLE`, rough); composite backward is charged as its forward.
  * Adam: 7 float32 streams per parameter (read p, g, m, v; write p, m, v); the guards (train_step's
    finiteness checks) read every gradient once.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nerf.components.occupancy import march, march_terminated
from nerf.components.volume import (
    composite_packed,
    distortion_loss_packed,
    trunc_exp,
    weights_from_density_packed,
)
from nerf.config import HashGridFieldConfig, get_preset
from nerf.engine.optim import build_optimiser
from nerf.engine.precision import resolve_precision
from nerf.engine.step import colour_loss, non_finite_gradients, train_step
from nerf.fields.hashgrid import FastField
from nerf.fields.mlp import FieldOutput
from nerf.kernels import extensions as kernels
from nerf.models.fast import FastModel
from nerf.models.registry import make_model
from nerf.models.vanilla import RenderResult, composite_to_world, fixed_background, normalise_rays
from nerf.types import RayBatch, SceneBox
from pipeline.core.errors import NerflabError

BOX = SceneBox((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
# (in, out) of the tiny-MLP GEMMs timed at [tiny_rows, in] @ [in, out]
TINY_SHAPES = (
    (32, 32),
    (32, 16),
)
PHASES = ("march", "encode", "mlp", "composite", "backward", "optimizer", "guards")
# march: the packed sampler + sample positions; encode: the hash grid; mlp: density net, SH of the
# directions, colour net, activations; composite: weights, per-ray sums, the loss; backward:
# loss.backward(); optimizer: zero_grad + Adam's step; guards: train_step's finiteness checks of the
# loss and the gradients

# + 16 F: per axis scale, floor, frac, 1 - frac (12); 8 corner weights of 2 products each (16);
# then the weighted sum, a multiply-add per corner and feature (16 F); integer hashing not counted
INTERP_FLOPS_PER_LEVEL = 28
# rough: each candidate step writes t (4), x (12), long cell coords (24), cell index (8) and masks
# (2), ~48 B, each read back once
MARCH_BYTES_PER_CANDIDATE = 96
# rough: inputs sigma, dt, t (12) + ray_ids (8, read by 4 ops) + rgb (12), and ~10 [m]
# float32/float64 temporaries (tau, float64 cumsum, transmittance, alpha, weights, weighted rgb/t)
COMPOSITE_BYTES_PER_SAMPLE = 128
ADAM_BYTES_PER_PARAM = 7 * 4  # read p, g, m, v; write p, m, v (float32)
# a bf16 square GEMM below this fraction of fp32's is reported as "supported but slow"
BF16_SLOW = 0.1
# a 1-minute load average above this before the run: the report warns that others share the CPU
BUSY_LOAD = 0.5


class RooflineError(NerflabError):
    """The roofline cannot be measured for this model (e.g. a contracted model, or no samples)."""


@dataclass(frozen=True)
class RooflineConfig:
    """Sizes of one roofline run (``PRESETS``: ``default``, and the smaller ``quick``)."""

    gemm_side: int = 1024  # side of the large square GEMM
    tiny_rows: int = 65536  # rows M of the tiny-MLP GEMMs
    copy_mb: int = 256  # MB of the streaming copy (read once and written once per repeat)
    gathers: int = 1 << 22  # random row gathers from a one-level table per repeat
    repeats: int = 7  # timed repeats per limit (median), after one warm-up
    n_rays: int = 2048  # rays per training step (the fast preset's batch_rays)
    steps: int = 8  # timed training steps per method (median), after one warm-up
    sphere_radius: float = 0.5  # occupancy: cells whose centre lies within this radius are occupied
    seed: int = 0  # model initialisation, rays and jitter


PRESETS: dict[str, RooflineConfig] = {
    "default": RooflineConfig(),
    "quick": RooflineConfig(
        gemm_side=512, tiny_rows=16384, copy_mb=64, gathers=1 << 20, repeats=3, n_rays=512, steps=2
    ),
}


# --------------------------------------------------------------------------------------------
# Machine limits


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs, after one untimed warm-up."""
    fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def gemm_flops_per_s(m: int, k: int, n: int, dtype: torch.dtype, repeats: int) -> float:
    """Sustained FLOP/s (``2 m k n`` per product) of ``[m, k] @ [k, n]`` in ``dtype``."""
    a, b = torch.randn(m, k).to(dtype), torch.randn(k, n).to(dtype)
    out = torch.empty(m, n, dtype=dtype)
    return 2.0 * m * k * n / median_seconds(lambda: torch.mm(a, b, out=out), repeats)


def copy_bytes_per_s(megabytes: int, repeats: int) -> float:
    """Streaming bandwidth: bytes read + written per second by ``dst.copy_(src)`` of ``megabytes``
    MB."""
    n = max(1, megabytes * 2**20 // 4)
    src, dst = torch.ones(n), torch.empty(n)
    return 2.0 * src.nbytes / median_seconds(lambda: dst.copy_(src), repeats)


def gather_rate(rows: int, features: int, n: int, repeats: int) -> tuple[float, float]:
    """``(gathers/s, gathered bytes/s)`` of ``n`` random rows of a ``[rows, features]`` fp32 table.

    Bytes count the table entries gathered (``n * features * 4``), not the indices read or the
    output written: the hash grid's corner lookups are such row gathers.
    """
    g = torch.Generator().manual_seed(0)
    table = torch.rand(rows, features, generator=g)
    idx = torch.randint(0, rows, (n,), generator=g)
    out = torch.empty(n, features)
    s = median_seconds(lambda: torch.index_select(table, 0, idx, out=out), repeats)
    return n / s, n * features * 4 / s


def bf16_support() -> tuple[bool, str]:
    """Whether bf16 matmuls are worth timing here: :func:`nerf.engine.precision.resolve_precision`'s
    run-time detection says the CPU has bf16 units, and a small bf16 matmul runs (never raises)."""
    precision, reason = resolve_precision("auto", torch.device("cpu"))
    if precision != "bf16":
        return False, reason
    try:
        torch.mm(torch.ones(8, 8, dtype=torch.bfloat16), torch.ones(8, 8, dtype=torch.bfloat16))
    except RuntimeError as e:
        return False, f"bf16 matmul failed: {e}"
    return True, reason


@dataclass(frozen=True)
class MachineLimits:
    """What this machine sustains, measured with torch (rates per second)."""

    threads: int  # torch.get_num_threads() during the measurement
    gemm_side: int  # side of the square GEMM
    gemm_square_fp32: float  # FLOP/s, [side, side] @ [side, side]
    gemm_tiny_fp32: dict[str, float]  # FLOP/s by shape "MxK@KxN"
    bf16: str  # "supported (reason)", "supported but slow: ..." or "unsupported (reason)"
    gemm_square_bf16: float | None  # FLOP/s; None where bf16 is unsupported
    gemm_tiny_bf16: dict[str, float] | None
    copy_bytes_per_s: float  # streaming copy, bytes read + written
    gathers_per_s: float  # random row gathers of one hash level's table
    gather_bytes_per_s: float  # table bytes gathered
    gather_table: str  # the gathered table's shape, "[rows, F] fp32"

    @property
    def mlp_flops_per_s(self) -> float:
        """The MLP phases' limit: the fp32 rate of the first tiny shape (``[M, 32] @ [32, 32]``)."""
        return next(iter(self.gemm_tiny_fp32.values()))


def _shape_key(m: int, k: int, n: int) -> str:
    return f"{m}x{k}@{k}x{n}"


def measure_limits(
    cfg: RooflineConfig, table_rows: int = 2**17, features: int = 2
) -> MachineLimits:
    """Measure :class:`MachineLimits` at ``cfg``'s sizes; the gather table is one hash level's."""
    r, side, m = cfg.repeats, cfg.gemm_side, cfg.tiny_rows
    tiny32 = {
        _shape_key(m, k, n): gemm_flops_per_s(m, k, n, torch.float32, r) for k, n in TINY_SHAPES
    }
    ok, reason = bf16_support()
    sq16 = gemm_flops_per_s(side, side, side, torch.bfloat16, r) if ok else None
    tiny16 = (
        {_shape_key(m, k, n): gemm_flops_per_s(m, k, n, torch.bfloat16, r) for k, n in TINY_SHAPES}
        if ok
        else None
    )
    gps, gbps = gather_rate(table_rows, features, cfg.gathers, r)
    sq32 = gemm_flops_per_s(side, side, side, torch.float32, r)
    status = f"{'supported' if ok else 'unsupported'} ({reason})"
    if sq16 is not None and sq16 < BF16_SLOW * sq32:  # runs, but emulated or on a slow path
        status = f"supported but slow: square GEMM at {sq16 / sq32:.2f}x fp32 ({reason})"
    return MachineLimits(
        torch.get_num_threads(),
        side,
        sq32,
        tiny32,
        status,
        sq16,
        tiny16,
        copy_bytes_per_s(cfg.copy_mb, r),
        gps,
        gbps,
        f"[{table_rows}, {features}] fp32",
    )


# --------------------------------------------------------------------------------------------
# Cost per sample, from the field


def linear_layers(module: nn.Module) -> list[nn.Linear]:
    """Every ``nn.Linear`` inside ``module`` (the field's density, colour and residual MLPs)."""
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def mlp_flops_per_sample(module: nn.Module) -> int:
    """Forward FLOPs per sample: ``sum 2 * in * out`` over the module's ``nn.Linear`` layers."""
    return sum(2 * lin.in_features * lin.out_features for lin in linear_layers(module))


def encode_gathers_per_sample(levels: int) -> int:
    """Table rows read per sample: the 8 corners of the sample's cell at every level."""
    return levels * 8


def encode_bytes_per_sample(levels: int, features: int) -> int:
    """Table bytes gathered per sample: ``levels * 8 corners * F features * 4 bytes`` (fp32)."""
    return encode_gathers_per_sample(levels) * features * 4


def encode_flops_per_sample(levels: int, features: int) -> int:
    """Interpolation FLOPs per sample (an estimate, :data:`INTERP_FLOPS_PER_LEVEL` + 16 F per
    level)."""
    return levels * (INTERP_FLOPS_PER_LEVEL + 16 * features)


@dataclass(frozen=True)
class SampleCost:
    """Work per sample of a fast field's training step (see the module docstring's conventions)."""

    mlp_flops_fwd: int  # 2 * in * out over the field's nn.Linear layers
    mlp_flops_bwd: int  # 2x forward
    encode_gathers: int  # levels * 8 corner rows
    encode_bytes: int  # levels * 8 * F * 4
    encode_flops: int  # interpolation, estimated
    encode_scatter_bytes: int  # backward: each corner's F floats read and written (2x encode_bytes)
    table_grad_bytes: int  # per step, not per sample: zeroing the [L, T, F] fp32 table gradient
    n_params: int  # parameters Adam updates


def sample_cost(field: FastField) -> SampleCost:
    """:class:`SampleCost` of ``field``: FLOPs from its modules, bytes from its config."""
    cfg: HashGridFieldConfig = field.cfg
    levels = cfg.levels if field.grid is not None else 0
    fwd = mlp_flops_per_sample(field)
    table = field.grid.table.numel() * 4 if field.grid is not None else 0
    f = cfg.features_per_level
    return SampleCost(
        fwd,
        2 * fwd,
        encode_gathers_per_sample(levels),
        encode_bytes_per_sample(levels, f),
        encode_flops_per_sample(levels, f),
        2 * encode_bytes_per_sample(levels, f),
        table,
        sum(p.numel() for p in field.parameters()),
    )


def phase_limit_seconds(
    cost: SampleCost, n_samples: float, candidates: float, n_params: int, limits: MachineLimits
) -> dict[str, float]:
    """Seconds each phase of one step would take at its limit (module docstring), by phase name."""
    bw, gather, flops = limits.copy_bytes_per_s, limits.gathers_per_s, limits.mlp_flops_per_s
    composite = n_samples * COMPOSITE_BYTES_PER_SAMPLE / bw
    return {
        "march": candidates * MARCH_BYTES_PER_CANDIDATE / bw,
        "encode": n_samples * cost.encode_gathers / gather,
        "mlp": n_samples * cost.mlp_flops_fwd / flops,
        "composite": composite,
        "backward": (
            n_samples * cost.mlp_flops_bwd / flops
            + n_samples * cost.encode_gathers / gather
            + cost.table_grad_bytes / bw
            + composite
        ),
        "optimizer": n_params * ADAM_BYTES_PER_PARAM / bw,
        "guards": n_params * 4 / bw,
    }


# --------------------------------------------------------------------------------------------
# The training step, phase by phase


class PhaseClock:
    """Seconds per phase: ``lap(name)`` charges the time since the previous lap (or creation) to
    ``name``."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._t
        self._t = now


class PhasedForward(NamedTuple):
    result: RenderResult  # what model(rays, generator, train=True) returns
    n_samples: int  # packed samples the field evaluated
    candidates: int  # ray steps the marcher considered: n_rays * steps of the longest ray


def field_from_encoding(field: FastField, enc: Tensor, d: Tensor) -> FieldOutput:
    """:meth:`FastField.forward` after the grid: ``enc [m, L * F]`` (or ``[m, 3]``), ``d [m, 3]``
    unit."""
    h = field.density_net(enc)
    sigma = trunc_exp(h[:, :1].float())
    geo = h[:, 1:]
    if field.residual_net is not None:
        sh = field._sh(d, geo.dtype)
        logits = field.color_net(geo) + field.residual_net(torch.cat([geo, sh], -1))
    elif field.cfg.view_dependence:
        logits = field.color_net(torch.cat([geo, field._sh(d, geo.dtype)], -1))
    else:
        logits = field.color_net(geo)
    return FieldOutput(torch.sigmoid(logits.float()), sigma)


def phased_forward(
    model: FastModel, rays: RayBatch, generator: torch.Generator | None, clock: PhaseClock
) -> PhasedForward:
    """``model(rays, generator, train=True)`` piece by piece, each piece charged to a phase of
    ``clock``.

    Mirrors :meth:`FastModel.forward`'s training path (uncontracted models): march (+ sample
    positions) -> encode (the grid) -> mlp (density and colour nets) -> composite (weights, per-ray
    sums; the caller adds the loss and laps ``"composite"``). Raises :class:`RooflineError` for a
    contracted model or a batch without samples (the model's zero-sample branch is not timed).
    """
    if model.contracted:
        raise RooflineError(
            "the roofline mirrors the uncontracted fast model's forward; got a contracted model"
        )
    o, d, near, far = normalise_rays(rays, model.box)
    n, s = o.shape[0], model.sampling
    if s.early_stop_eps > 0 and s.early_stop_in_training:
        p = march_terminated(
            o,
            d,
            near,
            far,
            model.grid,
            model.step,
            generator,
            s.perturb,
            model.field.density,
            s.early_stop_eps,
        )
    else:
        p = march(o, d, near, far, model.grid, model.step, generator, s.perturb)
    if len(p.t) == 0:
        raise RooflineError(f"no samples in a batch of {n} rays: is the occupancy grid empty?")
    bg = model.bg_model(d) if model.bg_model is not None else fixed_background(model)
    x = o[p.ray_ids] + p.t[:, None] * d[p.ray_ids]  # [m, 3]
    dd = d[p.ray_ids]  # [m, 3]
    candidates = n * math.ceil(float((far - near).max()) / model.step)
    clock.lap("march")
    enc = model.field.grid(x) if model.field.grid is not None else x  # [m, L * F]
    clock.lap("encode")
    out = field_from_encoding(model.field, enc, dd)
    clock.lap("mlp")
    w = weights_from_density_packed(out.sigma[:, 0], p.dt, p.ray_ids)
    comp = composite_packed(w.weights, out.rgb, p.t, p.ray_ids, n, bg)
    reg = None
    if s.distortion == "on" and s.distortion_weight > 0:
        reg = (
            s.distortion_weight * distortion_loss_packed(w.weights, p.s, p.dt, p.ray_ids, n).mean()
        )
    result = RenderResult(composite_to_world(comp, model.box), None, len(p.t) / max(n, 1), reg)
    return PhasedForward(result, len(p.t), candidates)


def photometric_loss(
    result: RenderResult, target: Tensor, loss_space: str, chroma_weight: float = 1.0
) -> Tensor:
    """:func:`nerf.trainer.train_step`'s loss without appearance transforms (``target [n, 3]``
    linear)."""
    loss = colour_loss(result.fine.rgb.float(), target, loss_space, chroma_weight)
    return loss if result.regulariser is None else loss + result.regulariser.float()


def phased_step(
    model: FastModel,
    opt: torch.optim.Optimizer,
    rays: RayBatch,
    target: Tensor,
    generator: torch.Generator,
    lr: float,
    loss_space: str,
    chroma_weight: float = 1.0,
) -> tuple[dict[str, float], PhasedForward]:
    """One :func:`nerf.trainer.train_step` (fp32, no appearance) with seconds per phase of
    :data:`PHASES`."""
    clock = PhaseClock()
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    clock.lap("optimizer")
    f = phased_forward(model, rays, generator, clock)
    loss = photometric_loss(f.result, target, loss_space, chroma_weight)
    clock.lap("composite")
    if not torch.isfinite(loss):
        raise RooflineError(f"loss is {loss.item()} (non-finite)")
    clock.lap("guards")
    loss.backward()
    clock.lap("backward")
    if non_finite_gradients(list(model.named_parameters())):
        raise RooflineError("non-finite gradients")
    clock.lap("guards")
    opt.step()
    clock.lap("optimizer")
    return clock.seconds, f


def synthetic_rays(n: int, seed: int = 0) -> tuple[RayBatch, Tensor]:
    """``n`` rays from ``(0, 0, 3)`` fanning towards the box centre, and random target colours
    ``[n, 3]``."""
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(n, 3).contiguous()
    d = nn.functional.normalize(
        torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    return RayBatch(o, d), torch.rand(n, 3, generator=g)


def occupy_sphere(model: FastModel, radius: float) -> float:
    """Mark occupied only the grid cells whose centre lies within ``radius`` of the box centre;
    returns the occupied fraction (an object scene after the grid has settled)."""
    inside = torch.linalg.norm(model.grid.cell_centres(), dim=-1) <= radius
    model.grid.occupied.copy_(inside)
    return model.grid.occupied_fraction()


@dataclass(frozen=True)
class StepTiming:
    """Median seconds per phase and per plain train_step, with the samples they evaluated."""

    phase_s: dict[str, float]  # by phase name (PHASES), median over steps
    phased_total_s: float  # median of the per-step sums of phases
    train_step_s: float  # median of nerf.trainer.train_step
    n_rays: int
    samples: float  # mean packed samples per step
    candidates: float  # mean marcher candidates per step
    occupied_fraction: float
    n_params: int
    kernel: str  # which hash grid and marcher ran (nerf.kernels.extensions.status, march_status)


def time_steps(cfg: RooflineConfig) -> tuple[StepTiming, FastModel]:
    """Time ``cfg.steps`` phased steps and as many plain train_steps (one warm-up each) of the fast
    preset."""
    run = get_preset("fast")
    torch.manual_seed(cfg.seed)
    model = make_model(run, BOX, (1.0, 1.0, 1.0))
    occ = occupy_sphere(model, cfg.sphere_radius)
    opt = build_optimiser(run, model, None)
    rays, target = synthetic_rays(cfg.n_rays, cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    lr, space, cw = run.train.lr, run.train.loss_space, run.train.chroma_weight
    phased_step(
        model, opt, rays, target, g, lr, space, cw
    )  # warm-up (allocator, oneDNN, the kernel's first load)
    per_step, samples, cands = [], [], []
    for _ in range(cfg.steps):
        sec, f = phased_step(model, opt, rays, target, g, lr, space, cw)
        per_step.append(sec)
        samples.append(f.n_samples)
        cands.append(f.candidates)
    train_step(model, opt, rays, target, g, lr, None, loss_space=space, chroma_weight=cw)
    plain = []
    for _ in range(cfg.steps):
        t0 = time.perf_counter()
        train_step(model, opt, rays, target, g, lr, None, loss_space=space, chroma_weight=cw)
        plain.append(time.perf_counter() - t0)
    phase_s = {k: statistics.median(s.get(k, 0.0) for s in per_step) for k in PHASES}
    timing = StepTiming(
        phase_s,
        statistics.median(sum(s.values()) for s in per_step),
        statistics.median(plain),
        cfg.n_rays,
        statistics.fmean(samples),
        statistics.fmean(cands),
        occ,
        sum(p.numel() for p in model.parameters()),
        f"{kernels.status()}, {kernels.march_status()}",
    )
    return timing, model


# --------------------------------------------------------------------------------------------
# Report


def phase_rows(timing: StepTiming, cost: SampleCost, limits: MachineLimits) -> list[dict]:
    """Per phase: seconds per step, samples/s, the limit's seconds and the achieved fraction of
    it."""
    lim = phase_limit_seconds(cost, timing.samples, timing.candidates, timing.n_params, limits)
    m = timing.samples
    achieved = {  # the rate of the phase's one resource, where it has one
        "march": (timing.candidates * MARCH_BYTES_PER_CANDIDATE, "B/s (rough)"),
        "encode": (m * cost.encode_gathers, "gathers/s"),
        "mlp": (m * cost.mlp_flops_fwd, "FLOP/s"),
        "composite": (m * COMPOSITE_BYTES_PER_SAMPLE, "B/s (rough)"),
        "optimizer": (timing.n_params * ADAM_BYTES_PER_PARAM, "B/s"),
        "guards": (timing.n_params * 4, "B/s"),
    }
    rows = []
    for k in PHASES:
        s = timing.phase_s[k]
        work, unit = achieved.get(k, (None, "mixed"))
        rows.append(
            {
                "phase": k,
                "s_per_step": s,
                "samples_per_s": m / s if s > 0 else None,
                "achieved": work / s if work is not None and s > 0 else None,
                "unit": unit,
                "limit_s": lim[k],
                "fraction_of_limit": lim[k] / s if s > 0 else None,
            }
        )
    return rows


def headline(timing: StepTiming, rows: list[dict]) -> dict:
    """Samples/s of the whole step (forward + backward + Adam) against the all-phases-at-their-limit
    time."""
    limit_s = sum(r["limit_s"] for r in rows)
    return {
        "samples_per_step": timing.samples,
        "train_step_s": timing.train_step_s,
        "phased_total_s": timing.phased_total_s,
        "samples_per_s": timing.samples / timing.train_step_s,
        "limit_s": limit_s,
        "limit_samples_per_s": timing.samples / limit_s,
        "fraction_of_limit": limit_s / timing.train_step_s,
    }


def _si(x: float | None, unit: str = "") -> str:
    if x is None:
        return "-"
    for p, f in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= f:
            return f"{x / f:.2f} {p}{unit}"
    return f"{x:.3g} {unit}"


class Report(NamedTuple):
    limits: MachineLimits
    cost: SampleCost
    timing: StepTiming
    rows: list[dict]  # phase_rows
    headline: dict  # headline()


def format_report(rep: Report) -> list[str]:
    """The report as printed lines."""
    limits, cost, timing, rows, head = rep
    sq = f"{limits.gemm_side}x{limits.gemm_side}@{limits.gemm_side}x{limits.gemm_side}"
    lines = [
        f"limits ({limits.threads} threads; median of repeats after a warm-up):",
        f"  fp32 GEMM {sq}: {_si(limits.gemm_square_fp32, 'FLOP/s')}",
    ]
    lines += [f"  fp32 GEMM {k}: {_si(v, 'FLOP/s')}" for k, v in limits.gemm_tiny_fp32.items()]
    lines.append(f"  bf16: {limits.bf16}")
    if limits.gemm_tiny_bf16 is not None:
        lines.append(f"  bf16 GEMM {sq}: {_si(limits.gemm_square_bf16, 'FLOP/s')}")
        lines += [f"  bf16 GEMM {k}: {_si(v, 'FLOP/s')}" for k, v in limits.gemm_tiny_bf16.items()]
    lines.append(f"  copy bandwidth (read + write): {_si(limits.copy_bytes_per_s, 'B/s')}")
    lines.append(
        f"  random gathers {limits.gather_table}: {_si(limits.gathers_per_s, 'gathers/s')} "
        f"({_si(limits.gather_bytes_per_s, 'B/s')} gathered)"
    )
    lines.append("cost per sample (fast field):")
    lines.append(
        f"  MLP forward {cost.mlp_flops_fwd} FLOP, backward {cost.mlp_flops_bwd} FLOP (2x forward)"
    )
    lines.append(
        f"  encoding: {cost.encode_gathers} gathers, {cost.encode_bytes} B gathered, "
        f"~{cost.encode_flops} interpolation FLOP (estimate); backward {cost.encode_scatter_bytes} "
        f"B scatter-add + {_si(cost.table_grad_bytes, 'B')} per step to zero the table gradient"
    )
    lines.append(
        f"step: {timing.n_rays} rays, {timing.samples:.0f} samples "
        f"({timing.samples / timing.n_rays:.1f}/ray), {timing.occupied_fraction:.3f} of the grid "
        f"occupied, {timing.n_params} params, {timing.kernel}"
    )
    cols = ("s/step", 9), ("samples/s", 10), ("achieved", 24), ("limit s", 9), ("of limit", 8)
    lines.append(f"  {'phase':10s} " + " ".join(f"{c:>{w}s}" for c, w in cols))
    for r in rows:
        frac = f"{r['fraction_of_limit']:.1%}" if r["fraction_of_limit"] is not None else "-"
        ach = _si(r["achieved"], r["unit"]) if r["achieved"] is not None else "mixed"
        lines.append(
            f"  {r['phase']:10s} {r['s_per_step']:9.4f} {_si(r['samples_per_s']):>10s} {ach:>24s} "
            f"{r['limit_s']:9.5f} {frac:>8s}"
        )
    lines.append(
        f"  sum of phases {head['phased_total_s']:.4f} s/step; plain train_step "
        f"{head['train_step_s']:.4f} s/step (ratio "
        f"{head['phased_total_s'] / head['train_step_s']:.2f})"
    )
    lines.append(
        f"headline: {_si(head['samples_per_s'])} samples/s (forward + backward + Adam); with every "
        f"phase at its limit {_si(head['limit_samples_per_s'])} samples/s ({head['limit_s']:.4f} "
        f"s/step): the step runs at {head['fraction_of_limit']:.1%} of this machine's roofline"
    )
    return lines


def measure(cfg: RooflineConfig) -> Report:
    """Step timings first (the model's table size sizes the gather), then the limits, at ``cfg``'s
    sizes."""
    timing, model = time_steps(cfg)
    fc = model.field.cfg
    limits = measure_limits(cfg, 2**fc.log2_table_size, fc.features_per_level)
    cost = sample_cost(model.field)
    rows = phase_rows(timing, cost, limits)
    return Report(limits, cost, timing, rows, headline(timing, rows))


def report_json(rep: Report, cfg: RooflineConfig, machine: dict) -> dict:
    return {
        "machine": machine,
        "torch": torch.__version__,
        "config": dataclasses.asdict(cfg),
        "limits": dataclasses.asdict(rep.limits),
        "cost_per_sample": dataclasses.asdict(rep.cost),
        "step": dataclasses.asdict(rep.timing),
        "phases": rep.rows,
        "headline": rep.headline,
    }


def load_average() -> float | None:
    """The 1-minute load average (None where the platform has none)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None
