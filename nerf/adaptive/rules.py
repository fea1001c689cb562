"""Model only what the scene requires: bounds, sampling, capacity, view dependence and background
derived from the data, each with its reason (docs/decisions.md#nerf-adaptive-rules).

Each rule is a small pure function of measured quantities returning a :class:`Decision`;
:func:`decide` applies them all when ``RunConfig.adaptive`` is set, :func:`decide_capture` only the
contraction, distortion and appearance rules otherwise; the run records them in its meta.json.

* bounds: the loader's box (:func:`nerf.data.loader.scene_box`), padded; near/far per ray from it.
* pixel footprint: ``f = d / fl`` world units per pixel, ``d`` the distance from a training camera
  to the nearest point of the box (the median over the training cameras).
* capacity: the finest hash-grid level ``N_max = box side / f``; the paper model's frequencies
  ``L = ceil(log2(N_max / 2))``; a hash table of ``6 N_max^2`` entries, a power of two, capped.
* sampling: a march step per footprint along the diagonal; occupancy cells of ~4 finest cells.
* view dependence: from synth's materials where known, else measured by the probe
  (:func:`nerf.adaptive.probe.probe_view_dependence`); a config that turned it off stays off.
* background: the fixed colour behind transparent renders, else a learned model; a texture model
  resolves a training pixel's angle (``2 pi fl`` columns), at most :data:`MAX_BACKGROUND_LEVELS`.
* footprint (hash-grid, ``"auto"``): on when the views' footprints spread over FOOTPRINT_SPAN.
* contraction (hash-grid model, ``"auto"``): on for opaque images without silhouettes, off for an
  object against transparency; when on, the finest resolution is doubled.
* distortion loss (hash-grid model, ``"auto"``): on, unless the space is not contracted and more
  than :data:`SOFT_ALPHA_FRACTION` of the silhouettes' pixels are partly transparent.
* appearance (``"auto"``): from synth's capture record; off for an object against transparency
  without one; else on when neighbouring views disagree by more than :data:`APPEARANCE_LUMINANCE`
  in log luminance or :data:`APPEARANCE_CHROMA` in log chromaticity. A config's on or off is kept.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from nerf import config as C
from nerf.adaptive import capacity
from nerf.components.appearance import neighbour_colour_disagreement
from nerf.components.background import BASE_ROWS
from nerf.data.loader import SceneData, Views, has_silhouettes
from nerf.models.registry import model_kind
from pipeline.core.errors import ConfigError

# footprint (hash-grid model, auto): on when the training views' footprints spread more than this
FOOTPRINT_SPAN = 2.0


@dataclass(frozen=True)
class Decision:
    name: str
    value: object
    reason: str


def view_footprints(data: SceneData, v: Views) -> np.ndarray:
    """``[n]`` each view's pixel footprint: (distance to the box) / focal length, world units."""
    lo, hi = np.array(data.box.lo), np.array(data.box.hi)
    eyes = v.poses[:, :3, 3]
    dist = np.linalg.norm(np.maximum(np.maximum(lo - eyes, 0.0), eyes - hi), axis=1)
    # a camera inside the box: its distance to the centre
    dist = np.where(dist > 0, dist, np.linalg.norm(eyes - (lo + hi) / 2, axis=1))
    fl = np.array([c.fl_x for c in v.cams])
    return dist / fl


def pixel_footprint(data: SceneData) -> float:
    """Median over the (finest) training cameras of :func:`view_footprints`, in world units."""
    return float(np.median(view_footprints(data, data.splits["train"])))


def footprint_span(data: SceneData) -> float:
    """How far the training views' pixel footprints spread: the ratio of the 90th to the 10th
    percentile, over every training view at every scale, of (distance to the box centre) / focal
    length (1 for one distance and resolution). The centre, not the nearest point of the box: a
    hand-held capture's cameras stand at about one distance from what they look at, but some of
    them close to the box's edge, whose distance to it says nothing about their footprint."""
    centre = (np.array(data.box.lo) + np.array(data.box.hi)) / 2
    f = np.concatenate(
        [
            np.linalg.norm(v.poses[:, :3, 3] - centre, axis=1) / np.array([c.fl_x for c in v.cams])
            for v in data.at_all_scales("train")
            if len(v)
        ]
    )
    return float(np.percentile(f, 90) / max(np.percentile(f, 10), 1e-300))


def footprint(cfg: C.RunConfig, data: SceneData) -> tuple[bool, str]:
    """Anti-aliasing by footprints (``field.footprint`` auto): on when :func:`footprint_span`
    exceeds :data:`FOOTPRINT_SPAN` (views at several distances or resolutions), else off; a
    config's on or off is kept."""
    if cfg.field.footprint != "auto":
        return cfg.field.footprint == "on", f"{cfg.field.footprint} in the configuration"
    span = footprint_span(data)
    scales = len(data.at_all_scales("train"))
    what = (
        f"the training views' pixel footprints span {span:.2f}x (90th / 10th percentile over "
        f"{scales} scale{'s' if scales > 1 else ''})"
    )
    if span > FOOTPRINT_SPAN:
        return True, f"{what}, more than {FOOTPRINT_SPAN:g}x: one point per sample would alias"
    return False, f"{what}, at most {FOOTPRINT_SPAN:g}x: points suffice"


def finest_resolution(box_side: float, footprint: float, lo: int = 32, hi: int = 4096) -> int:
    return int(np.clip(math.ceil(box_side / footprint), lo, hi))


def table_decision(f: C.HashGridFieldConfig, n_max: int, data: SceneData) -> tuple[int, str]:
    """The table size (log2 entries per level) from the images and the budget
    (:mod:`nerf.adaptive.capacity`), and the decision's reason: both needs, the bound that binds
    and what the table costs."""
    v = data.splits["train"]
    geometry = 6 * n_max**2
    pixels = int(v.images.shape[0] * v.images.shape[1] * v.images.shape[2])
    d = capacity.detail_fraction(v)
    k = capacity.views_per_point(v, data.box)
    seen = pixels * d / k
    t, bound = capacity.table_size_log2(
        geometry, seen, f.log2_table_size, f.table_budget_mb, f.levels, f.features_per_level
    )
    binds = {
        "geometry": "the geometry binds",
        "preset": f"the preset's 2^{f.log2_table_size} holds what the images show",
        "images": "what the images show binds",
        "budget": f"the {f.table_budget_mb:.0f} MB table budget binds",
    }[bound]
    return t, (
        f"geometry ~6 N_max^2 = {geometry:.3g} surface cells; images {pixels:.3g} px x {d:.0%} "
        f"detailed / {k:.1f} views per point = {seen:.3g} distinct cells: {binds}; 2^{t} x "
        f"{f.levels} levels costs {capacity.table_mb(t, f.levels, f.features_per_level):.0f} MB "
        "while training"
    )


def pe_frequencies(n_max: int, lo: int = 4, hi: int = 12) -> int:
    return int(np.clip(math.ceil(math.log2(max(n_max, 2) / 2)), lo, hi))


def view_dependence(data: SceneData) -> tuple[bool | None, str]:
    """From synth's materials where known; ``None`` where nothing says (the probe decides,
    :mod:`nerf.adaptive.probe`)."""
    m = data.meta
    if "view_dependent" in m and m["view_dependent"] is not None:
        mats = m.get("view_dependent_materials") or []
        if m["view_dependent"]:
            return True, f"synth meta: view-dependent materials {mats}"
        return (
            False,
            "synth meta: every material is diffuse (Lambertian), colour cannot depend on direction",
        )
    return None, "no material information (data from elsewhere): to be measured by the probe"


# training images with more transparent pixels (alpha < 0.5) than this show no environment
TRANSPARENT_FRACTION = 0.01


def background(data: SceneData) -> tuple[str, str]:
    """``"auto"`` (the fixed colour) when more than ``TRANSPARENT_FRACTION`` of the training pixels
    are transparent, else ``"learned"``: images without alpha, or opaque ones, show the
    environment."""
    v = data.splits["train"]
    transparent = float((v.alphas < 0.5).mean()) if v.alphas is not None else 0.0
    if transparent > TRANSPARENT_FRACTION:
        return "auto", (
            f"{transparent:.0%} of training pixels are transparent: composite over the "
            f"fixed colour {data.background}"
        )
    return "learned", "no transparent pixels (the environment is visible): learn a background model"


# the texture background's finest level at most 1024 x 2048 texels (6.3 M parameters)
MAX_BACKGROUND_LEVELS = 8


def background_levels(data: SceneData, cap: int = MAX_BACKGROUND_LEVELS) -> tuple[int, str]:
    """Levels of the texture background (:class:`nerf.components.background.EnvironmentTexture`):
    the finest level's texel no larger than a training pixel's angle ``1 / fl`` (the median focal
    length), i.e. at least ``2 pi fl`` columns around the horizon; each level doubles the coarsest
    ``2 BASE_ROWS`` columns."""
    fl = float(np.median([c.fl_x for c in data.splits["train"].cams]))
    need = 2 * math.pi * fl
    levels = int(np.clip(math.ceil(math.log2(max(need / (2 * BASE_ROWS), 1.0))) + 1, 1, cap))
    cols = 2 * BASE_ROWS << (levels - 1)
    return levels, (
        f"a training pixel spans {math.degrees(1 / fl):.3g} deg (focal {fl:.4g} px): "
        f"{need:.0f} columns around the horizon resolve it; {levels} levels give "
        f"{cols // 2} x {cols} texels" + (f" (capped at {cap} levels)" if cols < need else "")
    )


def contraction(cfg: C.RunConfig, data: SceneData) -> tuple[bool, str]:
    """Whether the space outside the box is contracted (module docstring), and why."""
    asked = cfg.sampling.contraction
    if not model_kind(cfg).unbounded:
        if asked == "on":
            raise ConfigError(
                "sampling.contraction = 'on' is implemented for the hash-grid field only "
                "(presets fast, balanced); the paper model samples the box"
            )
        return False, "the paper model samples the box (contraction is the hash-grid field's)"
    if asked != "auto":
        return asked == "on", f"{asked} in the configuration"
    v = data.splits["train"]
    transparent = float((v.alphas < 0.5).mean()) if v.alphas is not None else 0.0
    if has_silhouettes(v.alphas) or transparent > TRANSPARENT_FRACTION:
        return False, (
            f"an object against transparency ({transparent:.0%} of training pixels transparent): "
            "the space around it is empty"
        )
    what = "no alpha channel or masks" if v.alphas is None else "opaque alpha"
    return True, (
        f"opaque images without silhouettes ({what}): the background is real scene, contracted "
        "outside the box and marched to infinity"
    )


# fraction of the foreground with partial alpha above which it is volumetric
SOFT_ALPHA_FRACTION = 0.25


def soft_alpha_fraction(alphas: np.ndarray | None) -> float:
    """Of the pixels a silhouette covers at all (alpha > 0.05), the fraction that is partly
    transparent (alpha < 0.95): the anti-aliased rim of an opaque object (a few percent), most of
    smoke, hair or glass."""
    if alphas is None:
        return 0.0
    a = np.asarray(alphas, np.float32)
    covered = a > 0.05
    return float(((a < 0.95) & covered).sum() / max(int(covered.sum()), 1))


def distortion(
    cfg: C.RunConfig, contracted: bool, alphas: np.ndarray | None = None
) -> tuple[bool, str]:
    """Whether the distortion loss is on (module docstring), and why."""
    asked = cfg.sampling.distortion
    if asked != "auto":
        return asked == "on", f"{asked} in the configuration"
    if contracted:
        return True, (
            "contracted, unbounded scene: no empty background carves fog and floaters out of the "
            "volume; the distortion loss gathers each ray's weight into one surface"
        )
    soft = soft_alpha_fraction(alphas)
    if soft > SOFT_ALPHA_FRACTION:
        return False, (
            f"{soft:.0%} of the silhouettes' pixels are partly transparent: volumetric content, "
            "which a loss gathering each ray's weight into one surface would flatten"
        )
    return True, (
        f"opaque surfaces ({soft:.0%} of the silhouettes' pixels partly transparent: their rims): "
        "the background carves the space around the object, the distortion loss thins each surface "
        "(sharper texture and geometry, fewer samples per ray)"
    )


APPEARANCE_LUMINANCE = 0.14  # log-luminance disagreement of neighbouring views: on above this
APPEARANCE_CHROMA = 0.015  # log-chromaticity disagreement of neighbouring views: on above this


def synth_capture_drift(meta: dict) -> tuple[float, float] | None:
    """``(exposure stops, white-balance drift)`` synth recorded for its capture, or None (not a
    synth dataset)."""
    if meta.get("stage") != "synth":
        return None
    cap = (meta.get("config") or {}).get("capture")
    if not isinstance(cap, dict):
        return (0.0, 0.0)  # a synth meta without a capture record: no artefacts were rendered
    return float(cap.get("exposure_stops") or 0.0), float(cap.get("white_balance") or 0.0)


def appearance(cfg: C.RunConfig, data: SceneData) -> tuple[bool, str]:
    """Whether per-image colour transforms are learned (module docstring), and why."""
    asked = cfg.data.appearance
    if asked != "auto":
        return asked == "on", f"{asked} in the configuration"
    drift = synth_capture_drift(data.meta)
    if drift is not None:
        on = drift[0] > 0 or drift[1] > 0
        return on, (
            f"synth meta: exposure drift {drift[0]:g} stops, white-balance drift {drift[1]:g}: "
            + (
                "the views' colour is inconsistent"
                if on
                else "every view has the same colour response"
            )
        )
    v = data.splits["train"]
    if has_silhouettes(v.alphas):
        return (
            False,
            "an object against transparency without a capture record: one colour response assumed",
        )
    dis = neighbour_colour_disagreement(v.images, v.poses, v.alphas)
    on = dis.luminance > APPEARANCE_LUMINANCE or dis.chroma > APPEARANCE_CHROMA
    return on, (
        f"neighbouring views (median {dis.nearest_deg:.0f} degrees apart) disagree by "
        f"{dis.luminance:.3f} in log luminance (on above {APPEARANCE_LUMINANCE}) and "
        f"{dis.chroma:.4f} in log chromaticity (on above {APPEARANCE_CHROMA})"
    )


def bounds_reason(data: SceneData, padding: float) -> str:
    """Where the box came from (the loader's choice, see :func:`nerf.data.loader.scene_box`) and
    what it measured."""
    where = {
        "aabb": "the dataset's aabb"
        + (" (synth meta)" if data.meta.get("stage") == "synth" else ""),
        "visual_hull": "visual hull of the training silhouettes",
        "sfm_points": "box around the SfM sparse points (pose stage)",
        "frustum": "the cameras' common frustum",
        "checkpoint": "the resumed checkpoint's box",
        "refit": "refitted to the object the fast field found (nerf.adaptive.refit)",
        "cameras": "the cube near/far allow around the cameras",
    }.get(data.box_source, data.box_source)
    detail = f": {data.box_reason}" if data.box_reason else ""
    return f"{where}{detail}; padded by {padding:.0%}; near/far per ray from it"


def decide(cfg: C.RunConfig, data: SceneData) -> tuple[C.RunConfig, list[Decision]]:
    """Apply the rules to ``cfg`` (see module docstring); returns the new config and the
    decisions."""
    out: list[Decision] = []
    box_side = 2.0 * data.box.scale
    out.append(
        Decision(
            "bounds",
            {"lo": data.box.lo, "hi": data.box.hi, "source": data.box_source},
            bounds_reason(data, cfg.data.box_padding),
        )
    )
    fp = pixel_footprint(data)
    n_max = finest_resolution(box_side, fp)
    field, sampling = {}, {}
    contracted, why = contraction(cfg, data)
    if model_kind(cfg).unbounded:
        sampling["contraction"] = "on" if contracted else "off"
        out.append(Decision("contraction", contracted, why))
        dist, dwhy = distortion(cfg, contracted, data.splits["train"].alphas)
        sampling["distortion"] = "on" if dist else "off"
        out.append(Decision("distortion_loss", dist, dwhy))
        n_box = n_max
        # the grids span [-2, 2] in contracted units: the box holds half of each axis
        if contracted:
            n_max = finest_resolution(2 * box_side, fp)
        field["finest_resolution"] = max(n_max, cfg.field.base_resolution + 1)
        out.append(
            Decision(
                "finest_resolution",
                field["finest_resolution"],
                f"pixel footprint {fp:.4g} world units at the nearest training distance; box side "
                f"{box_side:.4g} -> {n_box} cells (no finer than the images resolve)"
                + ("; doubled: the contracted grid spans twice the box" if contracted else ""),
            )
        )
        t, why_t = table_decision(cfg.field, n_max, data)
        field["log2_table_size"] = t
        out.append(Decision("log2_table_size", t, why_t))
        on, why_f = footprint(cfg, data)
        field["footprint"] = "on" if on else "off"
        out.append(Decision("footprint", on, why_f))
        steps = int(
            np.clip(math.ceil(2 * math.sqrt(3) * box_side / fp / 2), 64, cfg.sampling.march_steps)
        )
        sampling["march_steps"] = steps
        out.append(
            Decision(
                "march_steps",
                steps,
                f"about one step per footprint along the diagonal (2 sqrt(3) "
                f"x side / footprint / 2 = {2 * math.sqrt(3) * box_side / fp / 2:.0f}), "
                f"capped at the preset's {cfg.sampling.march_steps}",
            )
        )
        occ = int(2 ** np.clip(round(math.log2(max(n_max / 4, 1))), 5, 7))
        occ = min(occ, cfg.sampling.occupancy_resolution)
        sampling["occupancy_resolution"] = occ
        out.append(
            Decision(
                "occupancy_resolution",
                occ,
                "about 4 finest cells per occupancy cell (32..128, capped by the preset)",
            )
        )
    else:
        L = pe_frequencies(n_max)
        field["pos_freqs"] = L
        out.append(
            Decision(
                "pos_freqs",
                L,
                f"highest frequency 2^(L-1) cycles per box half-side at most the "
                f"Nyquist limit of {n_max} footprints per side",
            )
        )
    vd, why = view_dependence(data)
    if not cfg.field.view_dependence:
        # The rule only removes what a scene does not need; it never overrides a config (or a
        # --no-view-dependence flag) that switched view dependence off.
        vd, why = False, "off in the configuration (the rule does not switch it back on)"
    field["view_dependence"] = True if vd is None else vd  # undecided: on until the probe says
    out.append(Decision("view_dependence", vd, why))
    bg, why = background(data)
    data_changes = {}
    if model_kind(cfg).unbounded:
        data_changes["background"] = bg
    out.append(Decision("background", bg if model_kind(cfg).unbounded else "auto", why))
    if model_kind(cfg).unbounded and bg == "learned" and cfg.data.background_model == "texture":
        levels, why = background_levels(data)
        data_changes["background_levels"] = levels
        out.append(Decision("background_levels", levels, why))
    app, why = appearance(cfg, data)
    data_changes["appearance"] = "on" if app else "off"
    out.append(Decision("appearance", app, why))
    new = C.replace(cfg, field=field, sampling=sampling, data=data_changes)
    return new, out


def decide_capture(cfg: C.RunConfig, data: SceneData) -> tuple[C.RunConfig, list[Decision]]:
    """Only the contraction and appearance rules, for a config without the adaptive rules whose
    settings say ``auto`` (the others are kept as they are)."""
    out, sampling, data_changes, field = [], {}, {}, {}
    if model_kind(cfg).unbounded and cfg.field.footprint == "auto":
        on, why = footprint(cfg, data)
        field["footprint"] = "on" if on else "off"
        out.append(Decision("footprint", on, why))
    if cfg.sampling.contraction == "auto":
        on, why = contraction(cfg, data)
        sampling["contraction"] = "on" if on else "off"
        out.append(Decision("contraction", on, why))
    if cfg.sampling.distortion == "auto" and model_kind(cfg).unbounded:
        on, why = distortion(cfg, sampling.get("contraction", cfg.sampling.contraction) == "on")
        sampling["distortion"] = "on" if on else "off"
        out.append(Decision("distortion_loss", on, why))
    if cfg.data.appearance == "auto":
        on, why = appearance(cfg, data)
        data_changes["appearance"] = "on" if on else "off"
        out.append(Decision("appearance", on, why))
    return C.replace(cfg, field=field, sampling=sampling, data=data_changes), out


def decisions_to_json(decisions: list[Decision]) -> list[dict]:
    return [asdict(d) for d in decisions]
