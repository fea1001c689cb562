"""Seconds per training step, rays/s, peak memory and render time of the fields, side by side.

Compares, in one invocation on the same machine:
  * ``straightforward``: a direct transcription of the paper's MLP in fp32 (the skip connection
    materialised with ``torch.cat``, out-of-place ReLUs) -- what a first implementation does;
  * ``nerflab fp32`` and ``nerflab bf16``: our field (split skip matmul, one cast of the encoded
    inputs, in-place activations) in fp32 and under bf16 autocast (AMX/AVX512-bf16 on CPUs that
    have it, read at run time).
Each configuration runs in a fresh subprocess so its peak RSS is its own.

    nerflab bench-speed [--quick] [--json OUT.json]          (make bench-nerf)
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time

import torch
from torch import nn

from nerf.components.rays import render_image_rays
from nerf.config import get_preset
from nerf.engine.precision import autocast_factory
from nerf.engine.step import train_step
from nerf.fields.mlp import FieldOutput, NerfMLP
from nerf.models.vanilla import NerfModel
from nerf.types import RayBatch, SceneBox


class StraightforwardMLP(NerfMLP):
    """The paper's MLP written the obvious way (the benchmark baseline and a test oracle)."""

    def forward(self, x, d):
        c = self.cfg
        ex = self.encode_x(x)
        h = ex
        for i, layer in enumerate(self.trunk):
            h = torch.relu(layer(h))
            if i in c.skips:
                h = torch.cat([h, ex], -1)
        raw = self.sigma_head(h)
        sigma = (
            torch.relu(raw) if c.density_activation == "relu" else nn.functional.softplus(raw - 1.0)
        )
        feat = self.feature(h)
        if c.view_dependence:
            feat = torch.cat([feat, self.encode_d(d)], -1)
        rgb = torch.sigmoid(self.color_out(torch.relu(self.color_hidden(feat))))
        return FieldOutput(rgb.float(), sigma.float())


VARIANTS = {
    "paper": get_preset("paper"),
    "small": get_preset("paper-small"),
}  # 4x128, 32 + 64 samples


def _model(variant: str, impl: str):
    cfg = VARIANTS[variant]
    cls = StraightforwardMLP if impl == "straightforward" else NerfMLP
    torch.manual_seed(0)
    return NerfModel(
        cls(cfg.field),
        cls(cfg.field),
        SceneBox((-1.0,) * 3, (1.0,) * 3),
        cfg.sampling,
        (1.0, 1.0, 1.0),
    )


def _rays(n: int, seed: int = 0):
    g = torch.Generator()
    g.manual_seed(seed)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(n, 3).contiguous()
    d = torch.nn.functional.normalize(
        torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    return RayBatch(o, d), torch.rand(n, 3, generator=g)


def one(
    variant: str, impl: str, precision: str, n_rays: int, steps: int, render_sides: list[int]
) -> dict:
    """Time ``steps`` training steps (after one warm-up) and renders; runs in its own process."""

    dev = torch.device("cpu")
    model = _model(variant, impl)
    opt = torch.optim.Adam(model.parameters(), lr=5e-4)
    ac = autocast_factory(precision, dev)
    g = torch.Generator()
    g.manual_seed(0)
    rays, tgt = _rays(n_rays)
    train_step(model, opt, rays, tgt, g, 5e-4, ac)  # warm-up (allocator, oneDNN kernels)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        train_step(model, opt, rays, tgt, g, 5e-4, ac)
        times.append(time.perf_counter() - t0)
    renders = {}
    model.eval()
    for side in render_sides:
        r, _ = _rays(side * side, seed=1)
        t0 = time.perf_counter()
        render_image_rays(
            model, r.origins.reshape(side, side, 3), r.dirs.reshape(side, side, 3), 4096, ac
        )
        renders[f"render_{side}_s"] = time.perf_counter() - t0
    med = statistics.median(times)
    return {
        "variant": variant,
        "impl": impl,
        "precision": precision,
        "rays": n_rays,
        "steps": steps,
        "s_per_step": med,
        "rays_per_s": n_rays / med,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **renders,
    }


def run_all(quick: bool) -> list[dict]:
    plan = []
    for variant in ("small", "paper"):
        for n_rays in (1024,) if quick else (1024, 4096):
            steps = 1 if (variant == "paper" and (n_rays == 4096 or quick)) else 3
            for impl, prec in (
                ("straightforward", "fp32"),
                ("nerflab", "fp32"),
                ("nerflab", "bf16"),
            ):
                sides = []
                if n_rays == 1024 and impl == "nerflab":
                    sides = (
                        [100] if (variant == "paper" and (quick or prec == "fp32")) else [100, 256]
                    )
                plan.append((variant, impl, prec, n_rays, steps, sides))
    rows = []
    for variant, impl, prec, n_rays, steps, sides in plan:
        args = [
            sys.executable,
            "-m",
            "pipeline.commands",
            "bench-speed",
            "--one",
            variant,
            impl,
            prec,
            str(n_rays),
            str(steps),
            ",".join(map(str, sides)),
        ]
        out = subprocess.run(args, capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        extra = " ".join(f"{k}={v:.2f}" for k, v in row.items() if k.startswith("render_"))
        print(
            f"{variant:6s} {impl:16s} {prec:5s} {n_rays:5d} rays: {row['s_per_step']:7.3f} s/step "
            f"{row['rays_per_s']:8.0f} rays/s  peak {row['peak_rss_mb']:6.0f} MB  {extra}",
            flush=True,
        )
    return rows


def summarise(rows: list[dict]) -> list[str]:
    lines = []
    for variant in ("small", "paper"):
        for n in (1024, 4096):
            base = next(
                (
                    r
                    for r in rows
                    if r["variant"] == variant and r["rays"] == n and r["impl"] == "straightforward"
                ),
                None,
            )
            if base is None:
                continue
            for r in rows:
                if r["variant"] == variant and r["rays"] == n and r["impl"] == "nerflab":
                    lines.append(
                        f"{variant} @ {n} rays: nerflab {r['precision']} is "
                        f"{base['s_per_step'] / r['s_per_step']:.2f}x the straightforward fp32 step"
                    )
    return lines


def machine_line(m: dict) -> str:
    """One line naming the machine a benchmark ran on (:func:`pipeline.core.machine.machine_info`'s
    ``m``)."""
    return (
        f"machine: {m.get('cpu', '?')}, {m['cpu_count']} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, flags {' '.join(m.get('cpu_flags', []))}"
    )
