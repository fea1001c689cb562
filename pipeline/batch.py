"""``nerflab batch`` / ``make batch``: scene x preset runs of synth -> pose -> train -> eval as one batch of jobs.

Every step of every run is a job of :mod:`pipeline.distributed` (``SCENE/synth``, ``SCENE/pose``,
``SCENE/train-PRESET-POSES``, ``SCENE/eval-PRESET-POSES``), each depending on the step before it;
the synth and pose steps of a scene are shared by its presets. The output layout is that of
``make pipeline`` per scene (``OUT/SCENE/data``, ``OUT/SCENE/pose``, ``OUT/SCENE/nerf-PRESET-POSES``,
``OUT/SCENE/eval-PRESET-POSES``), then ``summary.{csv,json,md}`` over every run
(:func:`pipeline.run.summarize`) and ``geometry.{csv,json,md}``, PSNR beside the geometry scores
(:func:`pipeline.geometry.write_geometry_table`); per-job logs and ``batch.json`` go to ``OUT/logs``.

Without ``--ray-address`` (or ``RAY_ADDRESS``) an embedded local Ray runs the jobs on this
machine's cores; ``--workers 1`` (or ``--no-ray``) runs them one after the other without Ray.
A finished step is never rerun, so an interrupted batch resumes where it stopped.

    python -m pipeline.batch --scenes default,glossy --presets fast --out runs/batch [--ray-address auto]

This module also holds the command-line pieces every batch-driven command shares
(:func:`add_ray_arguments`, :func:`batch_config`, :func:`progress_bar`, :func:`report`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .core.cliargs import non_negative_int, per_name, positive_float, positive_int, value_for
from .core.errors import EXIT_USER_ERROR, NerflabError
from .distributed import (
    BatchConfig,
    BatchError,
    BatchResult,
    Job,
    marker_exists,
    plan_lines,
    run_jobs,
    summary_lines,
)
from .geometry import write_geometry_table
from .run import plan, scene_layout, summarize

GPU_PRESETS = ("paper",)  # presets whose training asks for a GPU where the cluster has one
PYTHON_M = (sys.executable, "-m")


# --- the jobs of a batch of pipeline runs ------------------------------------------------------------------------


def step_job_name(scene: str, step: str, preset: str, poses: str) -> str:
    """``default/synth`` for a scene's shared steps, ``default/train-fast-colmap`` for a run's own."""
    return f"{scene}/{step}" if step in ("synth", "pose", "frames") else f"{scene}/{step}-{preset}-{poses}"


def pipeline_jobs(scenes: list[str], presets: list[str], poses: str, out: Path, res: int = 256,
                  views: int | None = None, spp: int = 64, iters: int | dict[str, int] | None = None,
                  minutes: float | dict[str, float] | None = None,
                  cpus: float = 1.0, gpus: float | None = None) -> list[Job]:
    """The steps of every scene x preset run as jobs, each after the step it reads.

    Args:
        iters, minutes: training steps / minutes of every run, or per preset (``{"fast": 2, "balanced": 4}``;
            a preset not named trains with its own schedule).
        cpus: CPUs of every job (its thread count).
        gpus: GPUs of every training and eval job (None: 1 for :data:`GPU_PRESETS`, else 0).

    Raises:
        NerflabError: a combination that cannot be planned (a capture scene with the true poses), or a
            per-preset budget naming a preset the batch does not run.
    """
    out = Path(out).absolute()
    for what, value in (("steps", iters), ("minutes", minutes)):
        unknown = sorted(set(value) - set(presets)) if isinstance(value, dict) else []
        if unknown:
            raise NerflabError(f"training {what} per preset name {', '.join(unknown)}, which the batch does not run "
                               f"(its presets: {', '.join(presets)})")
    jobs: dict[str, Job] = {}
    for scene in scenes:
        for preset in presets:
            try:
                steps = plan(scene, preset, poses, out / scene, res, views or (48 if scene_layout(scene) == "capture" else 40), spp)
            except ValueError as e:
                raise NerflabError(str(e)) from e
            prev = None
            for step, marker, args in steps:
                name = step_job_name(scene, step, preset, poses)
                args = [a for a in args if a != "--resume"]  # added per attempt, when a checkpoint exists
                resume_dir = None
                if step == "train":
                    it, mins = value_for(iters, preset), value_for(minutes, preset)
                    args += (["--iters", str(it)] if it else []) + (["--minutes", str(mins)] if mins else [])
                    resume_dir = str(Path(args[args.index("--out") + 1]) / "checkpoints")
                want_gpu = gpus if gpus is not None else (1.0 if preset in GPU_PRESETS else 0.0)
                jobs.setdefault(name, Job(
                    name, (*PYTHON_M, "pipeline.cli", *args), cwd=os.getcwd(), deps=(prev,) if prev else (),
                    num_cpus=cpus, num_gpus=want_gpu if step in ("train", "eval") else 0.0,
                    done=marker_exists(marker), resume_dir=resume_dir,
                    resume_args=("--resume",) if resume_dir else ()))
                prev = name
    return list(jobs.values())


# --- what every batch-driven command shares ----------------------------------------------------------------------


def add_ray_arguments(p: argparse.ArgumentParser, cpus_default: float | None | str = "auto") -> None:
    """The options of every command whose work runs as a batch of jobs (``cpus_default`` None: every core;
    ``"auto"``: :func:`cpus_per_job`'s rule, read the value with it)."""
    if cpus_default == "auto":
        every = "1 with Ray (jobs side by side), every core with --workers 1 (one job at a time)"
        cpus_default = None
    else:
        every = "this machine's core count" if cpus_default is None else f"{cpus_default:g}"
    g = p.add_argument_group("running the jobs (Ray)")
    g.add_argument("--ray-address", default=None,
                   help="an existing Ray cluster: auto, HOST:PORT or ray://HOST:PORT (default: RAY_ADDRESS, else an "
                        "embedded local Ray on this machine's cores)")
    g.add_argument("--workers", type=positive_int, default=None,
                   help="most jobs at once (default: as many as the CPUs allow); 1: no Ray, one after the other here")
    g.add_argument("--no-ray", action="store_true", help="the same as --workers 1")
    g.add_argument("--cpus-per-job", type=float, default=cpus_default,
                   help=f"CPUs each job reserves; its thread count follows (default {every})")
    g.add_argument("--gpus-per-job", type=float, default=None,
                   help="GPUs each training job reserves where the cluster has any (default: 1 for GPU work, else 0)")
    g.add_argument("--max-retries", type=non_negative_int, default=2, help="further attempts of a failed job (default 2)")
    g.add_argument("--dry-run", action="store_true", help="print the jobs, their resources and estimates; run nothing")


def batch_config(a: argparse.Namespace, log_dir: Path) -> BatchConfig:
    return BatchConfig(log_dir=Path(log_dir), address=a.ray_address, workers=1 if a.no_ray else a.workers,
                       max_retries=a.max_retries)


def cpus_per_job(a: argparse.Namespace) -> float:
    """The CPUs each job reserves (its thread count follows): ``--cpus-per-job``, else 1 where Ray runs jobs
    side by side and every core where they run one at a time (``--workers 1`` / ``--no-ray``), which a
    single thread would leave half idle."""
    if a.cpus_per_job is not None:
        return float(a.cpus_per_job)
    return 1.0 if uses_ray(a) else float(os.cpu_count() or 1)


def uses_ray(a: argparse.Namespace) -> bool:
    """Whether the command's jobs go through Ray (not ``--workers 1`` / ``--no-ray``)."""
    return not (a.no_ray or a.workers == 1)


def progress_bar(total: int | None = None, desc: str = "jobs"):
    """A progress callback for :func:`pipeline.distributed.run_jobs` (tqdm over jobs) and its closer."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="job", dynamic_ncols=True, file=sys.stderr)

    def on_event(event: str, name: str, c: dict) -> None:
        bar.total = c["total"]  # known to the caller only once the jobs are made
        if event != "submitted":
            bar.update(1)
        bar.set_postfix_str(f"done {c['done'] + c['up to date']} running {c['running']} failed "
                            f"{c['failed'] + c['skipped']} | {event} {name}", refresh=True)

    return on_event, bar.close


def run_with_bar(jobs: list[Job], cfg: BatchConfig, desc: str) -> BatchResult:
    on_event, close = progress_bar(len(jobs), desc)
    try:
        return run_jobs(jobs, cfg, on_event)
    finally:
        close()


def ray_hint(e: Exception) -> str:
    """What to add to a CLI's error message when Ray could not be started or joined."""
    return " (--workers 1 or --no-ray runs without Ray)" if isinstance(e, BatchError) and "Ray" in str(e) else ""


def report(result: BatchResult, prog: str) -> None:
    """The per-job lines, and each failure's error with its log's tail, on stderr."""
    print("\n".join(summary_lines(result)), file=sys.stderr)
    for j in result.failed:
        print(f"{prog}: job {j.name} {j.status}: {j.error}", file=sys.stderr)


# --- the command ---------------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", default="default,glossy", help="comma-separated scenes (default: default,glossy)")
    p.add_argument("--presets", default="fast", help="comma-separated presets (default: fast)")
    p.add_argument("--poses", default="colmap", choices=["colmap", "true"], help="train on COLMAP or on the true poses")
    p.add_argument("--out", default="runs/batch", help="output root (default runs/batch)")
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--views", type=int, default=None, help="views rendered (default 40; the capture scene 48)")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--iters", type=per_name(positive_int),
                   help="training steps (default: the preset's), or per preset: fast=1500,balanced=3000")
    p.add_argument("--minutes", type=per_name(positive_float),
                   help="stop each training after this many minutes, or per preset: fast=2,balanced=4")
    add_ray_arguments(p)


def _split(s: str) -> list[str]:
    return [x for x in s.replace(" ", ",").split(",") if x]


def run(a: argparse.Namespace) -> int:
    out = Path(a.out)
    try:
        jobs = pipeline_jobs(_split(a.scenes), _split(a.presets), a.poses, out, a.res, a.views, a.spp, a.iters,
                             a.minutes, cpus_per_job(a), a.gpus_per_job)
        if a.dry_run:
            print("\n".join(plan_lines(jobs)))
            return 0
        result = run_with_bar(jobs, batch_config(a, out / "logs"), "batch")
    except NerflabError as e:
        print(f"nerflab batch: error: {e}{ray_hint(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    report(result, "nerflab batch")
    rows = summarize(out)
    print((out / "summary.md").read_text())
    write_geometry_table(out)  # PSNR beside Chamfer-L1 and F-score (pipeline.geometry)
    print((out / "geometry.md").read_text())
    print(f"jobs: {out / 'logs' / 'batch.json'} (per-job logs beside it)")
    return result.exit_code or (0 if rows else 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="nerflab batch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
