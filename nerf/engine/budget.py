"""The memory a training step or a render chunk needs, estimated before any work.

The estimate is rays x samples per ray x bytes per sample, plus a base. Each model kind gives its
bytes per ray (``step_bytes_per_ray`` of :class:`nerf.models.registry.ModelKind`: forward
activations, their gradients, the packed-sample bookkeeping), rounded up from the peak memory of
real steps so that the check refuses only what cannot fit
(docs/decisions.md#nerf-step-memory-estimate). Entry points: :func:`check_step_memory`,
:func:`chunk_memory_bytes`.
"""

from __future__ import annotations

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
