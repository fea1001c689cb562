"""Model only what the scene requires: derive bounds, sampling, capacity, view dependence and
background from the data, and say why.

Each rule is a small pure function of measured quantities, returning a :class:`Decision`; the
trainer applies them when ``RunConfig.adaptive`` is set, prints them and records them in the run's
meta.json.

* bounds: chosen by the loader (:func:`nerf.data.scene_box`: an explicit aabb, else the visual hull of
  the silhouettes, the SfM points, the cameras' common frustum), padded; near/far per ray from it.
* pixel footprint: ``f = d / fl`` world units per pixel, with ``d`` the distance from a training
  camera to the nearest point of the box (the finest detail any training image resolves).
* capacity: the finest hash-grid level needs no cell smaller than the footprint (Nyquist: the images
  carry no frequency above 1 / (2 f)), so ``N_max = box side / f``; the paper model's number of
  frequencies follows the same limit, ``L = ceil(log2(N_max / 2))``. The hash table holds the
  cells of a surface-like occupied volume: ``T ~ 6 N_max^2`` (the cells a closed surface crosses),
  rounded up to a power of two and capped.
* sampling: one marching step per footprint along the box diagonal; occupancy cells of about 4 finest
  cells, between 32 and 128 per side.
* view dependence: on when the synth meta says a material is view-dependent, off when every material
  is diffuse; without that knowledge the value is ``None`` and the trainer measures it
  (:func:`nerf.trainer.probe_view_dependence`: two short fits, with and without the direction,
  scored on held-out training views). A configuration (or the ``--no-view-dependence`` flag) that
  turned it off is never turned back on.
* background: transparent renders composite over a fixed colour; a visible environment (no
  transparent pixels in the training images) gets a learned background model.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from . import config as C
from .data import SceneData


@dataclass(frozen=True)
class Decision:
    name: str
    value: object
    reason: str


def pixel_footprint(data: SceneData) -> float:
    """Median over training cameras of (distance to the box) / focal length, in world units."""
    v = data.splits["train"]
    lo, hi = np.array(data.box.lo), np.array(data.box.hi)
    eyes = v.poses[:, :3, 3]
    dist = np.linalg.norm(np.maximum(np.maximum(lo - eyes, 0.0), eyes - hi), axis=1)
    dist = np.where(dist > 0, dist, np.linalg.norm(eyes - (lo + hi) / 2, axis=1))  # camera inside the box
    fl = np.array([c.fl_x for c in v.cams])
    return float(np.median(dist / fl))


def finest_resolution(box_side: float, footprint: float, lo: int = 32, hi: int = 4096) -> int:
    return int(np.clip(math.ceil(box_side / footprint), lo, hi))


def table_size_log2(n_max: int, cap: int = 19, floor: int = 14) -> int:
    return int(np.clip(math.ceil(math.log2(6 * n_max**2)), floor, cap))


def pe_frequencies(n_max: int, lo: int = 4, hi: int = 12) -> int:
    return int(np.clip(math.ceil(math.log2(max(n_max, 2) / 2)), lo, hi))


def view_dependence(data: SceneData) -> tuple[bool | None, str]:
    """From synth's materials where known; ``None`` where nothing says (the trainer's probe decides)."""
    m = data.meta
    if "view_dependent" in m and m["view_dependent"] is not None:
        mats = m.get("view_dependent_materials") or []
        if m["view_dependent"]:
            return True, f"synth meta: view-dependent materials {mats}"
        return False, "synth meta: every material is diffuse (Lambertian), colour cannot depend on direction"
    return None, "no material information (data from elsewhere): to be measured by the probe"


TRANSPARENT_FRACTION = 0.01  # training images with more transparent pixels (alpha < 0.5) than this show no environment


def background(data: SceneData) -> tuple[str, str]:
    """``"auto"`` (the fixed colour) when more than ``TRANSPARENT_FRACTION`` of the training pixels are
    transparent, else ``"learned"``: images without alpha, or opaque ones, show the environment."""
    v = data.splits["train"]
    transparent = float((v.alphas < 0.5).mean()) if v.alphas is not None else 0.0
    if transparent > TRANSPARENT_FRACTION:
        return "auto", (f"{transparent:.0%} of training pixels are transparent: composite over the "
                        f"fixed colour {data.background}")
    return "learned", "no transparent pixels (the environment is visible): learn a background model"


def bounds_reason(data: SceneData, padding: float) -> str:
    """Where the box came from (the loader's choice, see :func:`nerf.data.scene_box`) and what it measured."""
    where = {"aabb": "the dataset's aabb" + (" (synth meta)" if data.meta.get("stage") == "synth" else ""),
             "visual_hull": "visual hull of the training silhouettes",
             "sfm_points": "box around the SfM sparse points (pose stage)",
             "frustum": "the cameras' common frustum",
             "checkpoint": "the resumed checkpoint's box",
             "refit": "refitted to the object the fast field found (nerf.refit)",
             "cameras": "the cube near/far allow around the cameras"}.get(data.box_source, data.box_source)
    detail = f": {data.box_reason}" if data.box_reason else ""
    return f"{where}{detail}; padded by {padding:.0%}; near/far per ray from it"


def decide(cfg: C.RunConfig, data: SceneData) -> tuple[C.RunConfig, list[Decision]]:
    """Apply the rules to ``cfg`` (see module docstring); returns the new config and the decisions."""
    out: list[Decision] = []
    box_side = 2.0 * data.box.scale
    out.append(Decision("bounds", {"lo": data.box.lo, "hi": data.box.hi, "source": data.box_source},
                        bounds_reason(data, cfg.data.box_padding)))
    fp = pixel_footprint(data)
    n_max = finest_resolution(box_side, fp)
    field, sampling = {}, {}
    if cfg.field.kind == "hashgrid":
        field["finest_resolution"] = max(n_max, cfg.field.base_resolution + 1)
        out.append(Decision("finest_resolution", field["finest_resolution"],
                            f"pixel footprint {fp:.4g} world units at the nearest training distance; box side "
                            f"{box_side:.4g} -> {n_max} cells (no finer than the images resolve)"))
        t = min(table_size_log2(n_max), cfg.field.log2_table_size)
        field["log2_table_size"] = t
        out.append(Decision("log2_table_size", t, f"~6 N_max^2 = {6 * n_max**2} surface cells, capped at "
                                                  f"2^{cfg.field.log2_table_size} by the preset"))
        steps = int(np.clip(math.ceil(2 * math.sqrt(3) * box_side / fp / 2), 64, cfg.sampling.march_steps))
        sampling["march_steps"] = steps
        out.append(Decision("march_steps", steps, f"about one step per footprint along the diagonal (2 sqrt(3) "
                                                  f"x side / footprint / 2 = {2 * math.sqrt(3) * box_side / fp / 2:.0f}), "
                                                  f"capped at the preset's {cfg.sampling.march_steps}"))
        occ = int(2 ** np.clip(round(math.log2(max(n_max / 4, 1))), 5, 7))
        occ = min(occ, cfg.sampling.occupancy_resolution)
        sampling["occupancy_resolution"] = occ
        out.append(Decision("occupancy_resolution", occ, "about 4 finest cells per occupancy cell (32..128, "
                                                         "capped by the preset)"))
    else:
        L = pe_frequencies(n_max)
        field["pos_freqs"] = L
        out.append(Decision("pos_freqs", L, f"highest frequency 2^(L-1) cycles per box half-side at most the "
                                            f"Nyquist limit of {n_max} footprints per side"))
    vd, why = view_dependence(data)
    if not cfg.field.view_dependence:
        # The rule only removes what a scene does not need; it never overrides a config (or a
        # --no-view-dependence flag) that switched view dependence off.
        vd, why = False, "off in the configuration (the rule does not switch it back on)"
    field["view_dependence"] = True if vd is None else vd  # undecided: on until the probe says otherwise
    out.append(Decision("view_dependence", vd, why))
    bg, why = background(data)
    data_changes = {}
    if cfg.field.kind == "hashgrid":
        data_changes["background"] = bg
    out.append(Decision("background", bg if cfg.field.kind == "hashgrid" else "auto", why))
    new = C.replace(cfg, field=field, sampling=sampling, data=data_changes)
    return new, out


def decisions_to_json(decisions: list[Decision]) -> list[dict]:
    return [asdict(d) for d in decisions]
