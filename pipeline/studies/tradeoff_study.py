"""``nerflab tradeoff`` / ``make tradeoff``: test PSNR/SSIM against training time and render time.

Each configuration trains once under its largest wall-clock budget, checkpointing when training
time (validation and checkpoint I/O excluded) passes each budget; every checkpoint is scored on
held-out test views (:mod:`pipeline.eval.score`). Every training runs in its own process, so its
peak memory is its own. Output: ``results.json``, ``table.md``, ``tradeoff.png`` (PSNR vs training
time, PSNR vs render time per image) and the machine it ran on.

Configurations (:data:`SWEEP`, budgets in :data:`PLANS`): the named presets (``fast``, ``balanced``
with the adaptive rules; ``-fixed`` the same presets with the adaptive rules off, i.e. their fixed
defaults), ``paper-small`` and ``paper``, and a sweep of the fast preset's main knobs (finest
resolution, table size, samples per ray, batch size).

The configurations run as a batch of jobs (:mod:`pipeline.orchestrate.jobs`), each with every core
of a machine to itself (one at a time here, one per node on a cluster); ``--workers 1`` runs them
from this process.

    python -m pipeline.studies.tradeoff_study --out runs/tradeoff [--quick] \\
        [--scenes default,glossy] [--res 200]
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from nerf import config as C
from nerf.kernels import extensions as kernels
from nerf.trainer import train
from pipeline.core.fsutil import (
    directory_lock,
    fingerprint,
    refuse_non_directory,
    write_json_atomic,
    write_text_atomic,
)
from pipeline.core.machine import machine_info
from pipeline.eval.score import evaluate_run
from pipeline.orchestrate import scene_batch as B
from pipeline.orchestrate.jobs import BatchConfig, BatchResult, Job, run_jobs
from pipeline.studies.result_cache import dataset_fingerprint, keep_result
from pipeline.studies.result_cache import kept_result as cached_result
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

# A plan maps configuration names (keys of SWEEP) to their checkpoint budgets in seconds of
# training: open-ended data, not a record of fixed fields (``--configs`` builds one, results.json
# stores it).
PLANS: dict[str, dict[str, list[float]]] = {
    # fast and balanced share budgets up to 240 s, so the table says which is ahead at each
    "default": {
        "fast": [30, 60, 120, 180, 240],
        "fast-fixed": [30, 60, 120],
        "balanced": [60, 120, 180, 240],
        "balanced-fixed": [60, 120, 240],
        "paper-small": [60, 240],
        "paper": [60],
        "fast-res128": [60, 120],
        "fast-T15": [60, 120],
        "fast-march192": [60, 120],
        "fast-batch1024": [60, 120],
    },
    "quick": {"fast": [20, 45], "fast-fixed": [45], "paper-small": [45]},
}


def make_config(name: str, budgets: list[float], lr_schedule: str = "steps") -> C.RunConfig:
    """The configuration ``name`` trained under its largest budget, checkpointed at each. Budgets
    are seconds as floats whatever they were given as: a plan's ``60`` and a job's ``60.0`` are one
    configuration (and one fingerprint, :func:`result_key`)."""
    budgets = [float(b) for b in budgets]
    base, adaptive, over = SWEEP[name]
    cfg = C.get_preset(base)
    cfg = C.replace(cfg, preset=name, **{k: v for k, v in over.items()})
    cfg = dataclasses.replace(cfg, adaptive=adaptive)
    return C.replace(
        cfg,
        train={
            "minutes": max(budgets) / 60.0,
            "iters": 10**9,
            "ckpt_at_seconds": tuple(budgets),
            "val_every": 0,
            "ckpt_every": 0,
            "lr_schedule": lr_schedule,
        },
    )


def one(
    name: str,
    data_dir: str,
    run_dir: str,
    budgets: list[float],
    n_test: int,
    lr_schedule: str = "steps",
) -> dict:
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
        rows.append(
            {
                "config": name,
                "budget_s": float(ck.stem[5:-1]),
                "train_s": s["train_seconds"],
                "steps": s["checkpoint_step"],
                "psnr": s["psnr"],
                "ssim": s["ssim"],
                "delta_e": s.get("delta_e"),
                "render_s": s["render_s_median"],
                "image_size": s["image_size"],
            }
        )
    meta = json.loads(Path(run_dir, "meta.json").read_text())
    return {
        "config": name,
        "rows": rows,
        "steps": res.steps,
        "train_s": res.seconds,
        "wall_s": wall,
        "peak_rss_mb": peak,
        "s_per_step": res.seconds / max(res.steps, 1),
        "decisions": meta.get("decisions", []),
        "n_params": meta.get("n_params"),
    }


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
            style = (
                "-o"
                if not cfg["config"].startswith("fast-") or cfg["config"] == "fast-fixed"
                else "--."
            )
            axes[r, 0].plot(
                [x["train_s"] for x in rows], [x["psnr"] for x in rows], style, label=cfg["config"]
            )
            axes[r, 1].plot([rows[-1]["render_s"]], [rows[-1]["psnr"]], "o", label=cfg["config"])
        axes[r, 0].set(
            xscale="log",
            xlabel="training time (s)",
            ylabel="test PSNR (dB, sRGB)",
            title=f"{scene}: quality vs training time",
        )
        axes[r, 1].set(
            xscale="log",
            xlabel="render time per image (s)",
            ylabel="test PSNR (dB)",
            title=f"{scene}: quality vs render time",
        )
        for ax in axes[r]:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    m = results["machine"]
    fig.suptitle(
        f"{m.get('cpu', '?')}, {m.get('cpu_count')} cores, "
        f"torch threads {results['torch_threads']}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(results: dict) -> str:
    lines = []
    m = results["machine"]
    lines.append(
        f"Machine: {m.get('cpu', '?')}, {m.get('cpu_count')} cores, torch {results['torch']} with "
        f"{results['torch_threads']} threads; CPU flags: {' '.join(m.get('cpu_flags', []))}; "
        f"kernels: {results['kernels']}"
    )
    for scene, cfgs in results["scenes"].items():
        lines += [
            "",
            f"### {scene} ({results['res']}x{results['res']}, {results['n_test']} test views)",
            "",
            "| config | budget s | train s | steps | PSNR | SSIM | render s/img | s/step "
            "| peak MB |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for c in cfgs:
            for r in c["rows"]:
                lines.append(
                    f"| {c['config']} | {r['budget_s']:.0f} | {r['train_s']:.0f} | {r['steps']} "
                    f"| {r['psnr']:.2f} | {r['ssim']:.3f} | {r['render_s']:.2f} "
                    f"| {c['s_per_step']:.3f} | {c['peak_rss_mb']:.0f} |"
                )
    return "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True)
class Study:
    """What a trade-off study measures: the configurations of ``plan`` (name -> time budgets in
    seconds) on each scene at ``res`` pixels, scored on ``n_test`` held-out views, into ``out``."""

    out: Path
    scenes: list[str]
    res: int
    plan: dict
    n_test: int
    lr_schedule: str = "steps"

    @property
    def settings(self) -> tuple[list[str], int, dict, int, str]:
        """``(scenes, res, plan, n_test, lr_schedule)``."""
        return self.scenes, self.res, self.plan, self.n_test, self.lr_schedule


def run_study(study: Study) -> dict:
    """Run (or continue) the study here, one configuration after another; one writer at a time
    holds ``study.out``'s lock."""
    s = study
    out = refuse_non_directory(s.out)
    with directory_lock(out, "trade-off study"):
        return _run(out, s.scenes, s.res, s.plan, s.n_test, s.lr_schedule)


def _results_header(res: int, plan: dict, n_test: int) -> dict:
    import torch

    return {
        "machine": machine_info(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "kernels": f"{kernels.status()}; {kernels.march_status()}",
        "res": res,
        "n_test": n_test,
        "plan": plan,
        "scenes": {},
    }


def data_dir(out: Path, scene: str, res: int) -> Path:
    return out / "data" / f"{scene}_{res}"


def synth_data(scene: str, data: Path, res: int) -> None:
    synthesize(scene, data, RenderConfig(res=res, views=40, spp=64, seed=0))


def _print_row(scene: str, name: str, r: dict) -> None:
    best = r["rows"][-1] if r["rows"] else {}
    print(
        f"{scene:8s} {name:15s} {r['steps']:6d} steps {r['s_per_step']:.3f} s/step  "
        f"PSNR {best.get('psnr', float('nan')):.2f} dB after {best.get('train_s', 0):.0f} s, "
        f"render {best.get('render_s', float('nan')):.2f} s/img, peak {r['peak_rss_mb']:.0f} MB",
        flush=True,
    )


def _finish(out: Path, results: dict) -> dict:
    write_text_atomic(out / "table.md", _table(results))
    _plot(results, out / "tradeoff.png")
    write_json_atomic(out / "results.json", results)
    return results


def _run(out: Path, scenes: list[str], res: int, plan: dict, n_test: int, lr_schedule: str) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = _results_header(res, plan, n_test)
    for scene in scenes:
        data = data_dir(out, scene, res)
        synth_data(scene, data, res)
        results["scenes"][scene] = []
        for name, budgets in plan.items():
            run_dir = out / "runs" / scene / name
            if run_dir.exists():
                shutil.rmtree(run_dir)
            args = [
                sys.executable,
                "-m",
                "pipeline.commands",
                "tradeoff",
                "--one",
                name,
                str(data),
                str(run_dir),
                ",".join(map(str, budgets)),
                str(n_test),
                lr_schedule,
            ]
            p = subprocess.run(args, capture_output=True, text=True)
            if p.returncode != 0:
                print(f"{scene}/{name}: failed\n{p.stderr[-2000:]}", file=sys.stderr)
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            results["scenes"][scene].append(r)
            _print_row(scene, name, r)
            write_json_atomic(out / "results.json", results)
    return _finish(out, results)


# --- the study as a batch of jobs (pipeline.orchestrate.jobs) ------------------------------------
#
# A job renders each scene's dataset; a job per (scene, configuration) trains and scores it (the
# same --one process as above) and keeps its result beside its run directory with the fingerprint
# of its configuration, budgets, dataset and test count, so a finished one is not trained again.
# Each asks for every core of a machine by default: its budgets are seconds of training, which
# only mean the same thing when it has the machine to itself (a cluster runs one per node).


def result_path(out: Path, scene: str, name: str) -> Path:
    return out / "runs" / scene / f"{name}.result.json"


def result_key(name: str, budgets: list[float], data: Path, n_test: int, lr_schedule: str) -> str:
    return fingerprint(
        {
            "config": dataclasses.asdict(make_config(name, budgets, lr_schedule)),
            "data": dataset_fingerprint(data),
            "n_test": n_test,
        }
    )


def kept_result(
    out: Path, scene: str, name: str, budgets: list[float], res: int, n_test: int, lr_schedule: str
) -> dict | None:
    """The kept result of a finished (scene, configuration) whose fingerprint matches, else None."""
    path, data = result_path(out, scene, name), data_dir(out, scene, res)
    if not (data / "meta.json").exists():
        return None
    return cached_result(path, result_key(name, budgets, data, n_test, lr_schedule))


def has_kept_result(*args) -> bool:
    return kept_result(*args) is not None


def study_jobs(study: Study, cpus: float | None = None, gpus: float = 0.0) -> list[Job]:
    """A dataset job per scene, then a job per (scene, configuration) after it (``cpus`` default:
    every core)."""
    out = Path(study.out).absolute()
    scenes, res, plan, n_test, lr_schedule = study.settings
    cpus = cpus or float(os.cpu_count() or 1)
    cli = (*B.PYTHON_M, "pipeline.commands", "tradeoff", "--out", str(out))
    jobs = []
    for scene in scenes:
        data = data_dir(out, scene, res)
        jobs.append(
            Job(
                f"data/{scene}",
                (*cli, "--synth", scene, str(data), str(res)),
                cwd=str(out),
                num_cpus=cpus,
            )
        )
        for name, budgets in plan.items():
            b = ",".join(map(str, budgets))
            jobs.append(
                Job(
                    f"{scene}/{name}",
                    (
                        *cli,
                        "--one",
                        name,
                        str(data),
                        str(out / "runs" / scene / name),
                        b,
                        str(n_test),
                        lr_schedule,
                        "--result",
                        str(result_path(out, scene, name)),
                    ),
                    cwd=str(out),
                    deps=(f"data/{scene}",),
                    num_cpus=cpus,
                    num_gpus=gpus,
                    done=functools.partial(
                        has_kept_result, out, scene, name, budgets, res, n_test, lr_schedule
                    ),
                    estimate_s=max(budgets) * 1.5,
                )
            )
    return jobs


def run_batch(
    study: Study,
    cfg: BatchConfig,
    cpus: float | None = None,
    gpus: float = 0.0,
    progress=None,
) -> tuple[BatchResult, dict]:
    """The study as a batch of jobs, then its table from the kept results (a failed configuration is
    left out)."""
    out = refuse_non_directory(study.out)
    scenes, res, plan, n_test, lr_schedule = study.settings
    with directory_lock(out, "trade-off study"):
        out.mkdir(parents=True, exist_ok=True)
        batch = run_jobs(study_jobs(study, cpus, gpus), cfg, progress)
        results = _results_header(res, plan, n_test)
        for scene in scenes:
            results["scenes"][scene] = []
            for name, budgets in plan.items():
                r = kept_result(out, scene, name, budgets, res, n_test, lr_schedule)
                if r is not None:
                    results["scenes"][scene].append(r)
                    _print_row(scene, name, r)
        return batch, _finish(out, results)


def one_job(
    name: str,
    data: str,
    run_dir: str,
    budgets: list[float],
    n_test: int,
    lr_schedule: str,
    result: Path,
) -> dict:
    """One configuration as a batch job: trained afresh, its result kept with its fingerprint."""
    shutil.rmtree(run_dir, ignore_errors=True)
    r = one(name, data, run_dir, budgets, n_test, lr_schedule)
    keep_result(result, result_key(name, budgets, Path(data), n_test, lr_schedule), r)
    return r
