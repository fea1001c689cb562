"""What a training session holds: the run's state, its clock, its ray rate and the stop signals
held back until a step ends."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import torch

from nerf import config as C
from nerf.components.appearance import AppearanceTransforms
from nerf.data.loader import SceneData, Views
from nerf.engine.raypool import DepthPool, RayPool
from nerf.models.base import TrainingCallback


@dataclass(frozen=True)
class RefitState:
    """What the trainer keeps between occupancy updates (and in checkpoints)."""

    history: tuple[float, ...] = ()  # occupied fraction after each update so far
    done: bool = False  # the box was refitted, or the refit was decided against

    def to_json(self) -> dict:
        return {"history": list(self.history), "done": self.done}

    @staticmethod
    def from_json(d: dict | None) -> "RefitState":
        return (
            RefitState()
            if not d
            else RefitState(tuple(float(x) for x in d["history"]), bool(d["done"]))
        )


class TrainClock:
    """Training seconds so far (this and earlier sessions), validation and checkpoint I/O
    excluded."""

    def __init__(self, before: float = 0.0):
        self.before = before  # seconds trained by earlier sessions of this run
        self._t0 = time.perf_counter()
        self._paused = 0.0  # seconds of this session spent validating and checkpointing

    def __call__(self) -> float:
        return self.before + time.perf_counter() - self._t0 - self._paused

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """Time spent inside does not count as training."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._paused += time.perf_counter() - t0


class RayRate:
    """Rays per second over the steps since the last :meth:`take`."""

    def __init__(self):
        self._t0, self._rays = time.perf_counter(), 0

    def add(self, n_rays: int) -> None:
        self._rays += n_rays

    def take(self) -> float:
        now = time.perf_counter()
        rate = self._rays / max(now - self._t0, 1e-9)
        self._t0, self._rays = now, 0
        return rate


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # what the training loop answers between steps


@dataclass
class PendingStop:
    """The stop signal that arrived while the loop was held (None: none yet)."""

    signum: int | None = None


def _act_now(signum: int, handler) -> None:
    """What ``signum`` would have done without the hold: the earlier Python handler, or the
    default action (SIGTERM's ends the process)."""
    if callable(handler):
        handler(signum, None)
    elif handler == signal.SIG_DFL:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


@contextlib.contextmanager
def stop_signals_held() -> Iterator[PendingStop]:
    """Inside, a first SIGINT or SIGTERM is only recorded in the yielded :class:`PendingStop`, so
    the caller stops at a point of its choosing (the training loop: at the end of a step, with a
    checkpoint of it); a second one acts at once, as it would without the hold. The handlers in
    place before are restored on exit.

    Signals ignored before (``SIG_IGN``) stay ignored; outside the main thread, where signals
    cannot be caught, nothing is held.
    """
    pending = PendingStop()
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def hold(signum, frame):
        if pending.signum is not None:
            _act_now(signum, before[signum])
        pending.signum = signum

    held = [s for s, h in before.items() if h is not None and h != signal.SIG_IGN]
    for s in held:
        signal.signal(s, hold)
    try:
        yield pending
    finally:
        for s in held:
            signal.signal(s, before[s])


@dataclass
class Run:
    """Everything a training session holds (mutable: ``step`` advances)."""

    cfg: C.RunConfig  # resolved (adaptive decisions applied)
    run_dir: Path
    data: SceneData
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    gen: torch.Generator  # draws ray batches and jitter; saved with every checkpoint
    device: torch.device
    autocast: Callable | None
    step: int  # steps done
    clock: TrainClock
    rays: RayPool  # the training pool (nerf.engine.raypool)
    val_views: Views  # the validation split (the training split when there is none)
    meta: dict  # meta.json as written
    pending_times: list[float] = field(default_factory=list)  # training times to checkpoint at
    # the config before the adaptive rules (re-decided after a box refit)
    base_cfg: C.RunConfig | None = None
    refit: RefitState = RefitState()  # the occupancy history that decides the one box refit
    # per-training-image colour transforms (data.appearance on)
    appearance: AppearanceTransforms | None = None
    extra_callbacks: list[TrainingCallback] = field(default_factory=list)  # the trainer's own hooks
    # training images all have this many pixels: a pool index // it is the image
    pixels_per_image: int = 1
    # (step, file name) of the newest checkpoint that holds the state at ``step`` (None: none yet)
    last_saved: tuple[int, str] | None = None
    # rays that end at the SfM points (train.sparse_depth on), None otherwise
    depth_rays: DepthPool | None = None
    # seconds this session spent before its first step (loading, decisions, probe; a first build of
    # the kernels excluded): the time cap covers them (nerf.engine.budget.capped_schedule)
    setup_seconds: float = 0.0

    def callbacks(self) -> list[TrainingCallback]:
        """The model's training callbacks (they follow a rebuilt model), then the trainer's own."""
        return self.model.training_callbacks(self.gen) + self.extra_callbacks
