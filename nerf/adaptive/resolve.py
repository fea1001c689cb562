"""A run config with every adaptive decision applied: the rules (:mod:`nerf.adaptive.rules`),
then the view-dependence probe (:mod:`nerf.adaptive.probe`) for what the data's metadata cannot
decide.
"""

from __future__ import annotations

import logging

from nerf import config as C
from nerf.adaptive.probe import settle_view_dependence
from nerf.adaptive.rules import Decision, decide, decide_capture, decisions_to_json
from nerf.data.loader import SceneData
from nerf.data.sparse_depth import SparseDepth
from nerf.models.registry import model_kind

log = logging.getLogger(__name__)


def resolve_config(
    cfg: C.RunConfig,
    data: SceneData,
    earlier: list[dict] = (),
    depth: SparseDepth | None = None,
) -> tuple[C.RunConfig, list[dict]]:
    """The adaptive rules applied to ``cfg`` (when it asks for them) and the decisions as JSON.

    ``earlier``: the decisions this run took before (meta.json of a resumed run, the decisions
    before a box refit); a view dependence the probe measured then is kept, not measured again.
    ``depth``: the run's sparse depth (:mod:`nerf.data.sparse_depth`), which the probe's fits use
    as the run will.
    """
    if not cfg.adaptive:
        cfg, dec = decide_capture(cfg, data)
        for d in dec:
            log.info("decision: %s = %s (%s)", d.name, d.value, d.reason)
        return cfg, decisions_to_json(dec)
    preset, (cfg, dec) = cfg, decide(cfg, data)
    measured = next(
        (
            d
            for d in earlier
            if d.get("name") == "view_dependence" and isinstance(d.get("value"), bool)
        ),
        None,
    )
    dec = [
        _undecided_view_dependence(probe_config(cfg, preset), data, d, measured, depth)
        if d.name == "view_dependence" and d.value is None
        else d
        for d in dec
    ]
    vd = next(d.value for d in dec if d.name == "view_dependence")
    cfg = C.replace(cfg, field={"view_dependence": bool(vd)})
    for d in dec:
        log.info("decision: %s = %s (%s)", d.name, d.value, d.reason)
    return cfg, decisions_to_json(dec)


def probe_config(decided: C.RunConfig, preset: C.RunConfig) -> C.RunConfig:
    """The config the view-dependence probe fits: the decided one, with the preset's hash table
    where the capacity rule grew it (:mod:`nerf.adaptive.capacity`). The probe's images are a few
    dozen pixels a side: the entries grown for the full-size images only make its two short fits
    noisier than the gain they compare."""
    if not model_kind(decided).unbounded:  # the kinds whose table the rules size (rules.decide)
        return decided
    t = min(decided.field.log2_table_size, preset.field.log2_table_size)
    return C.replace(decided, field={"log2_table_size": t})


def _undecided_view_dependence(
    cfg: C.RunConfig,
    data: SceneData,
    undecided: Decision,
    measured: dict | None,
    depth: SparseDepth | None,
) -> Decision:
    if measured is not None:
        reason = measured["reason"]
        return Decision(
            "view_dependence",
            measured["value"],
            reason
            if reason.startswith("measured earlier")
            else f"measured earlier in this run: {reason}",
        )
    return settle_view_dependence(cfg, data, undecided, depth)
