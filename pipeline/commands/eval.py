"""``nerflab eval``: the command line of :func:`pipeline.eval.evaluation.run_eval`."""

from __future__ import annotations

import argparse
import sys

from nerf.data.frame_paths import OutsideRootError
from pipeline.commands.args import add_renamed, non_negative_int, positive_int
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.eval.evaluation import LineageError, run_eval
from pipeline.eval.geometry import GeometryConfig
from pipeline.eval.videos import REPORT_VIDEO

# the text of ``nerflab eval --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Score a trained run's novel views against the held-out ground truth.

Renders the test views of the run's dataset (by default the synth dataset it came
from) and writes --out: metrics.json (PSNR, SSIM, colour and depth errors, LPIPS
with --lpips, the surface against the true meshes where they exist), views/ with
prediction | truth | error images, short orbit and depth videos, and index.html,
a static report of it all. The dataset must be the one the run was trained on
(--allow-other-data evaluates on another anyway and records the differences).
Render chunks estimated not to fit in memory are refused before any weights are
read, unless the run was trained with --allow-large.

Examples:
  nerflab eval runs/default --out runs/default-eval
  nerflab eval runs/default --out runs/default-eval --lpips lpips.pt --limit 4
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument(
        "--data",
        help="ground-truth dataset (default: the run's lineage: the synth dataset); "
        "it must be the dataset the run was trained on, or a copy of it",
    )
    p.add_argument(
        "--out", required=True, help="output directory (metrics.json, views/, index.html)"
    )
    p.add_argument(
        "--lpips", help="TorchScript LPIPS model; without it LPIPS is reported as absent"
    )
    p.add_argument(
        "--limit", type=positive_int, help="evaluate only the first N test views (1 or more)"
    )
    p.add_argument("--tradeoff-png", help="a trade-off plot to include in the report")
    p.add_argument(
        "--no-videos",
        action="store_true",
        help="leave out the report's short orbit and depth videos (orbit.mp4, depth.mp4)",
    )
    p.add_argument(
        "--grid-res",
        type=non_negative_int,
        default=GeometryConfig.resolution,
        help="grid samples along the longest side of the box whose surface is scored against the "
        f"true meshes (default {GeometryConfig.resolution}; 0: geometry not scored)",
    )
    add_renamed(p, "--geometry-resolution", "--grid-res", type=non_negative_int)
    p.add_argument(
        "--allow-other-data",
        action="store_true",
        help="evaluate on --data even when it is not the dataset the run was trained on "
        "(another scene, resolution or camera set); the differences are kept in metrics.json",
    )
    add_renamed(p, "--force", "--allow-other-data", action="store_true")
    p.add_argument(
        "--allow-outside-root",
        action="store_true",
        help="read images the dataset names outside its own directory (absolute or ../ paths; "
        "refused by default unless the run was trained with --allow-outside-root)",
    )


def run(a: argparse.Namespace) -> int:
    try:
        m = run_eval(
            a.run_dir,
            a.out,
            data_dir=a.data,
            lpips=a.lpips,
            limit=a.limit,
            tradeoff_png=a.tradeoff_png,
            force=a.allow_other_data,
            geometry=GeometryConfig(resolution=a.grid_res),
            videos=None if a.no_videos else REPORT_VIDEO,
            allow_outside_root=a.allow_outside_root,
        )
    except NerflabError as e:
        print(f"nerflab eval: error: {e}", file=sys.stderr)
        if isinstance(e, LineageError):
            print("nerflab eval: --allow-other-data evaluates on it anyway", file=sys.stderr)
        if isinstance(e, OutsideRootError):
            print("nerflab eval: --allow-outside-root reads them anyway", file=sys.stderr)
        print(f"nerflab eval: no report was written to {a.out}", file=sys.stderr)
        return EXIT_USER_ERROR
    s = m["summary"]
    extra = (
        f", depth abs-rel {s['depth_abs_rel']:.4f}" if s.get("depth_abs_rel") is not None else ""
    )
    app = (
        f" (after an affine colour fit: {s['psnr_affine']:.2f} dB whole image, {s['psnr_lr']:.2f} "
        "dB fitted on the left half, scored on the right)"
        if s.get("psnr_lr") is not None
        else ""
    )
    if s.get("chamfer_l1") is not None:
        extra += f", Chamfer-L1 {s['chamfer_l1']:.4f}, F-score@1% {s['fscore_1pct']:.3f}"
    if s.get("delta_e") is not None:
        extra += f", colour delta E {s['delta_e']:.2f} (chroma bias {s['chroma_bias']:+.2f})"
    print(
        f"{a.out}: PSNR {s['psnr']:.2f} dB{app}, SSIM {s['ssim']:.3f}{extra} over {s['n_views']} "
        f"test views; report {a.out}/index.html"
    )
    if s.get("by_scale"):
        scales = ", ".join(f"1/{g['scale']:g} {g['psnr']:.2f}" for g in s["by_scale"])
        print(
            f"{a.out}: PSNR by scale {scales} dB; mean over the {len(s['by_scale'])} scales "
            f"{s['psnr_scales_mean']:.2f} dB, SSIM {s['ssim_scales_mean']:.3f}"
        )
    if s.get("flicker_ratio") is not None:
        print(
            f"{a.out}: dolly flicker {s['flicker']:.4f} (the truth's {s['flicker_truth']:.4f}: "
            f"{s['flicker_ratio']:.2f}x)"
        )
    return 0
