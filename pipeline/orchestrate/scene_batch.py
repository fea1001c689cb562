"""``nerflab batch`` / ``make batch``: scene x preset runs of synth -> pose -> train -> eval as one
batch of jobs (:func:`pipeline_jobs`).

Every step of every run is a job of :mod:`pipeline.orchestrate.jobs` (``SCENE/synth``,
``SCENE/pose``, ``SCENE/train-PRESET-POSES``, ``SCENE/eval-PRESET-POSES``), each depending on the
step before it; the synth and pose steps of a scene are shared by its presets. The output layout is
that of ``make pipeline`` per scene (``OUT/SCENE/data``, ``OUT/SCENE/pose``,
``OUT/SCENE/nerf-PRESET-POSES``, ``OUT/SCENE/eval-PRESET-POSES``), then ``summary.{csv,json,md}``
over every run (:func:`pipeline.orchestrate.runner.summarize`) and ``geometry.{csv,json,md}``, PSNR
beside the geometry scores (:func:`pipeline.eval.geometry.write_geometry_table`); per-job logs and
``batch.json`` go to ``OUT/logs``.

Without ``--ray-address`` (or ``RAY_ADDRESS``) an embedded local Ray runs the jobs on this
machine's cores; ``--workers 1`` (or ``--no-ray``) runs them one after the other without Ray.
A finished step is never rerun, so an interrupted batch resumes where it stopped; a step is
finished when its output is complete and its ``step.json`` holds today's fingerprint
(:func:`pipeline.orchestrate.runner.check_step`), and an output made from other inputs or
arguments refuses the batch before any work, naming what changed.

    python -m pipeline.orchestrate.scene_batch --scenes default,glossy --presets fast \\
        --out runs/batch [--ray-address auto]

This module also holds the command-line pieces every batch-driven command shares
(:func:`add_ray_arguments`, :func:`batch_config`, :func:`progress_bar`, :func:`report`).
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

from nerf.engine.rundir import checkpoint_dir
from pipeline.core.errors import NerflabError
from pipeline.orchestrate.jobs import BatchResult, Job, summary_lines
from pipeline.orchestrate.runner import (
    plan,
    record_step,
    refuse_stale,
    scene_layout,
    step_up_to_date,
)

GPU_PRESETS = ("paper",)  # presets whose training asks for a GPU where the cluster has one
PYTHON_M = (sys.executable, "-m")


def value_for(value: float | int | dict[str, float | int] | None, name: str) -> float | int | None:
    """``value`` for ``name``: the single value, the named one, or None (unnamed: the default)."""
    return value.get(name) if isinstance(value, dict) else value


# --- the jobs of a batch of pipeline runs --------------------------------------------------------


def step_job_name(scene: str, step: str, preset: str, poses: str) -> str:
    """``default/synth`` for a scene's shared steps, ``default/train-fast-colmap`` for a run's
    own."""
    return (
        f"{scene}/{step}"
        if step in ("synth", "pose", "frames")
        else f"{scene}/{step}-{preset}-{poses}"
    )


def pipeline_jobs(
    scenes: list[str],
    presets: list[str],
    poses: str,
    out: Path,
    res: int = 256,
    views: int | None = None,
    spp: int = 64,
    iters: int | dict[str, int] | None = None,
    minutes: float | dict[str, float] | None = None,
    cpus: float = 1.0,
    gpus: float | None = None,
) -> list[Job]:
    """The steps of every scene x preset run as jobs, each after the step it reads.

    Args:
        iters, minutes: training steps / minutes of every run, or per preset
            (``{"fast": 2, "balanced": 4}``; a preset not named trains with its own schedule).
        cpus: CPUs of every job (its thread count).
        gpus: GPUs of every training and eval job (None: 1 for :data:`GPU_PRESETS`, else 0).

    Raises:
        NerflabError: a combination that cannot be planned (a capture scene with the true poses),
            or a per-preset budget naming a preset the batch does not run.
    """
    out = Path(out).absolute()
    for what, value in (("steps", iters), ("minutes", minutes)):
        unknown = sorted(set(value) - set(presets)) if isinstance(value, dict) else []
        if unknown:
            raise NerflabError(
                f"training {what} per preset name {', '.join(unknown)}, which the batch does not "
                f"run (its presets: {', '.join(presets)})"
            )
    jobs: dict[str, Job] = {}
    for scene in scenes:
        for preset in presets:
            try:
                steps = plan(
                    scene,
                    preset,
                    poses,
                    out / scene,
                    res,
                    views or (48 if scene_layout(scene) == "capture" else 40),
                    spp,
                )
            except ValueError as e:
                raise NerflabError(str(e)) from e
            it, mins = value_for(iters, preset), value_for(minutes, preset)
            budget = (["--iters", str(it)] if it else []) + (
                ["--minutes", str(mins)] if mins else []
            )
            steps = [s._replace(args=s.args + budget) if s.name == "train" else s for s in steps]
            refuse_stale(steps)  # an output made from other inputs: refused before any work
            prev, prev_step = None, None
            for step in steps:
                name = step_job_name(scene, step.name, preset, poses)
                # --resume is added per attempt, when a checkpoint exists
                resume_dir = str(checkpoint_dir(step.out)) if step.name == "train" else None
                want_gpu = gpus if gpus is not None else (1.0 if preset in GPU_PRESETS else 0.0)
                jobs.setdefault(
                    name,
                    Job(
                        name,
                        (*PYTHON_M, "pipeline.commands", *step.args),
                        cwd=os.getcwd(),
                        deps=(prev,) if prev else (),
                        num_cpus=cpus,
                        num_gpus=want_gpu if step.name in ("train", "eval") else 0.0,
                        done=functools.partial(step_up_to_date, step, prev_step),
                        resume_dir=resume_dir,
                        resume_args=("--resume",) if resume_dir else (),
                        on_done=functools.partial(record_step, step, prev_step),
                    ),
                )
                prev, prev_step = name, step
    return list(jobs.values())


def report(result: BatchResult, prog: str) -> None:
    """The per-job lines, and each failure's error with its log's tail, on stderr."""
    print("\n".join(summary_lines(result)), file=sys.stderr)
    for j in result.failed:
        print(f"{prog}: job {j.name} {j.status}: {j.error}", file=sys.stderr)
