"""``nerflab tradeoff`` / ``make tradeoff``: test PSNR/SSIM against training time and render time.

Each configuration trains once under its largest wall-clock budget, checkpointing when training
time (validation and checkpoint I/O excluded) passes each budget; every checkpoint is scored on
held-out test views (:mod:`pipeline.evaluate`). Every training runs in its own process, so its peak
memory is its own. Output: ``results.json``, ``table.md``, ``tradeoff.png`` (PSNR vs training time,
PSNR vs render time per image) and the machine it ran on.

Configurations: the named presets (``fast``, ``balanced`` with the adaptive rules; ``-fixed`` the
same presets with the adaptive rules off, i.e. their fixed defaults), ``paper-small`` and ``paper``,
and a sweep of the fast preset's main knobs (finest resolution, table size, samples per ray,
batch size).

    python -m pipeline.studies.tradeoff --out runs/tradeoff [--quick] [--scenes default,glossy] [--res 200]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from nerf import config as C
from nerf import kernels
from nerf.trainer import train
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.core.fsutil import directory_lock, refuse_non_directory, write_json_atomic, write_text_atomic
from pipeline.core.machine import machine_info
from pipeline.evaluate import evaluate_run
from synth.dataset import RenderConfig, synthesize

SWEEP = {
    # name: (base preset, adaptive, overrides)
    "fast": ("fast", True, {}),
    "fast-fixed": ("fast", False, {}),
    "balanced": ("balanced", True, {}),
    "balanced-fixed": ("balanced", False, {}),
    "paper-small": ("paper-small", False, {"train": {"precision": "auto"}}),
    "paper": ("paper", False, {"train": {"precision": "auto"}}),
    "fast-res128": ("fast", False, {"field": {"finest_resolution": 128}}),
    "fast-T15": ("fast", False, {"field": {"log2_table_size": 15}}),
    "fast-march192": ("fast", False, {"sampling": {"march_steps": 192}}),
    "fast-batch1024": ("fast", False, {"train": {"batch_rays": 1024}}),
}

# A plan maps configuration names (keys of SWEEP) to their checkpoint budgets in seconds of training:
# open-ended data, not a record of fixed fields (``--configs`` builds one, results.json stores it).
PLANS: dict[str, dict[str, list[float]]] = {
    "default": {"fast": [30, 60, 120], "fast-fixed": [30, 60, 120], "balanced": [60, 120, 240],
                "balanced-fixed": [60, 120, 240], "paper-small": [60, 240], "paper": [60],
                "fast-res128": [60, 120], "fast-T15": [60, 120], "fast-march192": [60, 120], "fast-batch1024": [60, 120]},
    "quick": {"fast": [20, 45], "fast-fixed": [45], "paper-small": [45]},
}


def make_config(name: str, budgets: list[float], lr_schedule: str = "steps") -> C.RunConfig:
    base, adaptive, over = SWEEP[name]
    cfg = C.get_preset(base)
    cfg = C.replace(cfg, preset=name, **{k: v for k, v in over.items()})
    import dataclasses

    cfg = dataclasses.replace(cfg, adaptive=adaptive)
    return C.replace(cfg, train={"minutes": max(budgets) / 60.0, "iters": 10**9, "ckpt_at_seconds": tuple(budgets),
                                 "val_every": 0, "ckpt_every": 0, "lr_schedule": lr_schedule})


def one(name: str, data_dir: str, run_dir: str, budgets: list[float], n_test: int, lr_schedule: str = "steps") -> dict:
    """Train one configuration and score its checkpoints (runs in its own process)."""

    cfg = make_config(name, budgets, lr_schedule)
    t0 = time.perf_counter()
    res = train(cfg, data_dir, run_dir)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows = []
    ckpts = sorted(Path(run_dir, "checkpoints").glob("time_*.pt"))
    for ck in ckpts:
        ev = evaluate_run(run_dir, checkpoint=ck, limit=n_test)
        s = ev["summary"]
        rows.append({"config": name, "budget_s": float(ck.stem[5:-1]), "train_s": s["train_seconds"],
                     "steps": s["checkpoint_step"], "psnr": s["psnr"], "ssim": s["ssim"],
                     "render_s": s["render_s_median"], "image_size": s["image_size"]})
    meta = json.loads(Path(run_dir, "meta.json").read_text())
    return {"config": name, "rows": rows, "steps": res.steps, "train_s": res.seconds, "wall_s": wall,
            "peak_rss_mb": peak, "s_per_step": res.seconds / max(res.steps, 1), "decisions": meta.get("decisions", []),
            "n_params": meta.get("n_params")}


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(results["scenes"])
    fig, axes = plt.subplots(len(scenes), 2, figsize=(12, 4.5 * len(scenes)), squeeze=False)
    for r, scene in enumerate(scenes):
        for cfg in results["scenes"][scene]:
            rows = cfg["rows"]
            if not rows:
                continue
            style = "-o" if not cfg["config"].startswith("fast-") or cfg["config"] == "fast-fixed" else "--."
            axes[r, 0].plot([x["train_s"] for x in rows], [x["psnr"] for x in rows], style, label=cfg["config"])
            axes[r, 1].plot([rows[-1]["render_s"]], [rows[-1]["psnr"]], "o", label=cfg["config"])
        axes[r, 0].set(xscale="log", xlabel="training time (s)", ylabel="test PSNR (dB, sRGB)", title=f"{scene}: quality vs training time")
        axes[r, 1].set(xscale="log", xlabel="render time per image (s)", ylabel="test PSNR (dB)", title=f"{scene}: quality vs render time")
        for ax in axes[r]:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    m = results["machine"]
    fig.suptitle(f"{m.get('cpu', '?')}, {m.get('cpu_count')} cores, torch threads {results['torch_threads']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(results: dict) -> str:
    lines = []
    m = results["machine"]
    lines.append(f"Machine: {m.get('cpu', '?')}, {m.get('cpu_count')} cores, torch {results['torch']} with "
                 f"{results['torch_threads']} threads; CPU flags: {' '.join(m.get('cpu_flags', []))}; "
                 f"kernels: {results['kernels']}")
    for scene, cfgs in results["scenes"].items():
        lines += ["", f"### {scene} ({results['res']}x{results['res']}, {results['n_test']} test views)", "",
                  "| config | budget s | train s | steps | PSNR | SSIM | render s/img | s/step | peak MB |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in cfgs:
            for r in c["rows"]:
                lines.append(f"| {c['config']} | {r['budget_s']:.0f} | {r['train_s']:.0f} | {r['steps']} | {r['psnr']:.2f} | "
                             f"{r['ssim']:.3f} | {r['render_s']:.2f} | {c['s_per_step']:.3f} | {c['peak_rss_mb']:.0f} |")
    return "\n".join(lines) + "\n"


def run(out: Path, scenes: list[str], res: int, plan: dict, n_test: int, lr_schedule: str = "steps") -> dict:
    """Run (or continue) the study into ``out``; one writer at a time holds ``out``'s lock."""
    out = refuse_non_directory(out)
    with directory_lock(out, "trade-off study"):
        return _run(out, scenes, res, plan, n_test, lr_schedule)


def _run(out: Path, scenes: list[str], res: int, plan: dict, n_test: int, lr_schedule: str) -> dict:
    import torch

    out.mkdir(parents=True, exist_ok=True)
    results = {"machine": machine_info(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
               "kernels": kernels.status(), "res": res, "n_test": n_test, "plan": plan, "scenes": {}}
    for scene in scenes:
        data = out / "data" / f"{scene}_{res}"
        synthesize(scene, data, RenderConfig(res=res, views=40, spp=64, seed=0))
        results["scenes"][scene] = []
        for name, budgets in plan.items():
            run_dir = out / "runs" / scene / name
            if run_dir.exists():
                import shutil

                shutil.rmtree(run_dir)
            args = [sys.executable, "-m", "pipeline.studies.tradeoff", "--one", name, str(data), str(run_dir),
                    ",".join(map(str, budgets)), str(n_test), lr_schedule]
            p = subprocess.run(args, capture_output=True, text=True)
            if p.returncode != 0:
                print(f"{scene}/{name}: failed\n{p.stderr[-2000:]}", file=sys.stderr)
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            results["scenes"][scene].append(r)
            best = r["rows"][-1] if r["rows"] else {}
            print(f"{scene:8s} {name:15s} {r['steps']:6d} steps {r['s_per_step']:.3f} s/step  "
                  f"PSNR {best.get('psnr', float('nan')):.2f} dB after {best.get('train_s', 0):.0f} s, "
                  f"render {best.get('render_s', float('nan')):.2f} s/img, peak {r['peak_rss_mb']:.0f} MB", flush=True)
            write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "table.md", _table(results))
    _plot(results, out / "tradeoff.png")
    write_json_atomic(out / "results.json", results)
    return results


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/tradeoff")
    p.add_argument("--quick", action="store_true", help="a few minutes: fast, fast-fixed and paper-small only")
    p.add_argument("--scenes", default="default", help="comma-separated built-in scenes (default: default)")
    p.add_argument("--res", type=int, default=200, help="image size (default 200)")
    p.add_argument("--configs", help="comma-separated subset of configurations")
    p.add_argument("--test-views", type=int, default=4, help="test views scored per checkpoint")
    p.add_argument("--lr-schedule", choices=["steps", "time"], default="steps",
                   help="time: each configuration's learning rate decays over its largest budget")
    p.add_argument("--one", nargs="+", help=argparse.SUPPRESS)


def run_args(a: argparse.Namespace) -> int:
    if a.one:
        name, data, run_dir, budgets, n_test, *rest = a.one
        sched = rest[0] if rest else "steps"
        print(json.dumps(one(name, data, run_dir, [float(b) for b in budgets.split(",")], int(n_test), sched)))
        return 0
    plan = dict(PLANS["quick" if a.quick else "default"])
    if a.configs:
        names = a.configs.split(",")
        unknown = [n for n in names if n not in SWEEP]
        if unknown:
            print(f"nerflab tradeoff: error: unknown configurations {unknown}; choose from {sorted(SWEEP)}",
                  file=sys.stderr)
            return EXIT_USER_ERROR
        plan = {n: PLANS["default"].get(n, [60, 120]) for n in names}
    try:
        results = run(Path(a.out), a.scenes.split(","), a.res, plan, a.test_views, a.lr_schedule)
    except NerflabError as e:
        print(f"nerflab tradeoff: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    print((Path(a.out) / "table.md").read_text())
    return 0 if any(c["rows"] for s in results["scenes"].values() for c in s) else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="nerflab tradeoff", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run_args(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
