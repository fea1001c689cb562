"""What a run may spend: the memory of a training step or a render chunk, estimated before any
work, and the time of the whole run, measured on its first steps.

Memory: rays x samples per ray x bytes per sample, plus a base. Each model kind gives its bytes per
ray (``step_bytes_per_ray`` of :class:`nerf.models.registry.ModelKind`: forward activations, their
gradients, the packed-sample bookkeeping), rounded up from the peak memory of real steps so that
the check refuses only what cannot fit (docs/decisions.md#nerf-step-memory-estimate). Entry points:
:func:`check_step_memory`, :func:`chunk_memory_bytes`.

Time: a run without a ``minutes`` budget and with a ``max_minutes`` cap times its steps
:data:`PACE_FROM_STEP` to :data:`PACE_AT_STEP`; when its setup and ``iters`` steps at that pace
would pass the cap, it trains for the cap less the setup instead, its learning rate decaying over
that time (:func:`capped_schedule`; docs/decisions.md#nerf-time-cap).
"""

from __future__ import annotations

import dataclasses

from nerf import config as C
from nerf.models.registry import model_kind
from pipeline.core.machine import check_memory

STEP_BASE_BYTES = 256 << 20  # the process, the model and the ray pool's share


def step_memory_bytes(cfg: C.RunConfig) -> int:
    """Estimated peak memory of one training step of ``cfg`` (before the adaptive rules, which only
    lower the marching steps): rays x samples per ray x bytes per sample, plus a base."""
    return STEP_BASE_BYTES + cfg.train.batch_rays * model_kind(cfg).step_bytes_per_ray(cfg)


def chunk_memory_bytes(cfg: C.RunConfig) -> int:
    """Estimated peak memory of rendering one chunk of ``cfg.train.chunk_rays`` rays (no gradients:
    half a training sample's bytes)."""
    per_ray = (step_memory_bytes(C.replace(cfg, train={"batch_rays": 1})) - STEP_BASE_BYTES) // 2
    return STEP_BASE_BYTES + cfg.train.chunk_rays * per_ray


def check_step_memory(cfg: C.RunConfig) -> None:
    """Refuse (:class:`~pipeline.core.machine.ResourceError`) a step that cannot fit in the
    available memory."""
    check_memory(
        step_memory_bytes(cfg),
        f"a training step of {cfg.train.batch_rays} rays ({cfg.preset} preset)",
        allow=cfg.train.allow_large_memory,
    )


PACE_FROM_STEP = 10  # the first steps fill caches and the occupancy grid: timed from here ...
PACE_AT_STEP = 40  # ... to here, where the run's schedule is decided


# a capped run trains at least this share of the cap, however long its setup took
MIN_TRAINING_SHARE = 0.5


def capped_schedule(
    t: C.TrainConfig, seconds_from: float, seconds_at: float, setup_seconds: float = 0.0
) -> tuple[C.TrainConfig, dict]:
    """The training schedule of ``t`` after its pace is measured: ``seconds_from`` and
    ``seconds_at`` are its training seconds at :data:`PACE_FROM_STEP` and :data:`PACE_AT_STEP`,
    ``setup_seconds`` what the session spent before its first step (loading, the decisions and the
    view-dependence probe), which the cap covers too: the cap bounds the stage, not only its steps.
    Returns ``t`` itself when ``iters`` fits the cap (or there is no cap, or a ``minutes`` budget
    rules), else ``t`` with ``minutes`` = the cap less the setup (at least
    :data:`MIN_TRAINING_SHARE` of it) and the time schedule; and the ``schedule`` decision that
    says which and why."""
    pace = (seconds_at - seconds_from) / (PACE_AT_STEP - PACE_FROM_STEP)  # seconds per step
    projected = seconds_at + (t.iters - PACE_AT_STEP) * pace
    measured = (
        f"{t.iters} steps at {pace:.3g} s a step (steps {PACE_FROM_STEP}-{PACE_AT_STEP}) take "
        f"about {projected / 60:.1f} min"
    )
    if t.minutes is not None:
        return t, {
            "name": "schedule",
            "value": f"{t.minutes:g} min",
            "reason": f"{measured}; the run's own budget of {t.minutes:g} min (no cap)",
        }
    if t.max_minutes is None:
        return t, {"name": "schedule", "value": "steps", "reason": f"{measured}; no time cap"}
    setup = f" after {setup_seconds:.0f} s of setup" if setup_seconds >= 1 else ""
    if projected + setup_seconds <= t.max_minutes * 60:
        return t, {
            "name": "schedule",
            "value": "steps",
            "reason": f"{measured}{setup}, within the {t.max_minutes:g}-minute cap",
        }
    minutes = max(t.max_minutes - setup_seconds / 60, MIN_TRAINING_SHARE * t.max_minutes)
    steps = int(minutes * 60 / pace)
    capped = dataclasses.replace(t, minutes=minutes, lr_schedule="time")
    return capped, {
        "name": "schedule",
        "value": f"{minutes:.3g} min",
        "reason": (
            f"{measured}{setup}, past the {t.max_minutes:g}-minute cap: trains "
            f"{minutes:.3g} min (about {steps} steps), the learning rate decaying over the "
            "time (max_minutes covers the setup; a number of steps or minutes of its own lifts "
            "the cap)"
        ),
    }
