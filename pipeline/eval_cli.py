"""``nerflab eval``: score a trained run's novel views against the held-out ground truth."""

from __future__ import annotations

import argparse
import sys

from .core.errors import EXIT_USER_ERROR, NerflabError
from .eval import run_eval


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument("--data", help="ground-truth dataset (default: the run's lineage: the synth dataset)")
    p.add_argument("--out", required=True, help="output directory (metrics.json, views/, index.html)")
    p.add_argument("--lpips", help="TorchScript LPIPS model; without it LPIPS is reported as absent")
    p.add_argument("--limit", type=int, help="evaluate only the first N test views")
    p.add_argument("--tradeoff-png", help="a trade-off plot to include in the report")


def run(a: argparse.Namespace) -> int:
    try:
        m = run_eval(a.run_dir, a.out, data_dir=a.data, lpips=a.lpips, limit=a.limit, tradeoff_png=a.tradeoff_png)
    except NerflabError as e:
        print(f"nerflab eval: error: {e}", file=sys.stderr)
        print(f"nerflab eval: no report was written to {a.out}", file=sys.stderr)
        return EXIT_USER_ERROR
    s = m["summary"]
    extra = f", depth abs-rel {s['depth_abs_rel']:.4f}" if s.get("depth_abs_rel") is not None else ""
    print(f"{a.out}: PSNR {s['psnr']:.2f} dB, SSIM {s['ssim']:.3f}{extra} over {s['n_views']} test views; "
          f"report {a.out}/index.html")
    return 0
