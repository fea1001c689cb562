"""The eval stage's geometry: a trained run's surface, and the pose stage's sparse points, against
synth's meshes (:func:`score_geometry`; the reasons: docs/decisions.md#pipeline-geometry-scores).

Truth. A synth dataset records the world-space meshes it rendered, ``meshes/mesh_I.ply`` with ``I``
the index of the mesh in meta.json's ``scene.meshes`` (role ``"object"``, the default, or
``"background"``: a ground plane or a room). Data without them (a user's capture, data from
elsewhere, a synth dataset whose meshes were deleted) is not scored, and the reason is recorded.

Frame. A run trained on the pose stage's recovered cameras lives in the reconstruction's frame; its
surface and the sparse points are mapped into the truth's frame with the pose stage's
``sim3_true_from_recon`` (meta.json), so every distance is in the truth's units. The sparse points
are stored in COLMAP's frame: ``p = applied_scale * (applied_transform @ [p_colmap, 1])`` first.

Protocol (:data:`PROTOCOL`; the scores are :mod:`pipeline.core.geometry_metrics`'):

* prediction: the file ``nerflab export RUN --mesh OUT --resolution R --colour none`` writes
  (:func:`nerf.export.mesh.export_mesh`, its defaults: the faces a training view sees, the largest
  pieces holding most of that area), the eval's ``mesh.ply``; scored whole, nothing cropped or
  left out (:func:`score_surface` scores any such file);
* accuracy: to every true surface (objects and background); the area share of the file hidden
  more than :data:`HIDDEN_MARGIN` of the diagonal behind synth's exact depth in every training view
  that frames it (inside an object) is reported as ``prediction_hidden_fraction``;
* completeness: over the true objects' surface some training camera sees (z-depth within
  :data:`SEEN_TOLERANCE` of the diagonal of synth's exact depth there);
* ``n_samples`` points by area on each surface; F-score at 1 % and 0.5 % of the box diagonal.
"""

from __future__ import annotations

import csv
import io
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from nerf.export.mesh import ExportConfig, ExportError, export_mesh
from nerf.inference import open_run
from pipeline.core import geometry_metrics as gm
from pipeline.core import imageio
from pipeline.core.conventions import intrinsics_from_json, project_opengl
from pipeline.core.depthio import read_frame_depth
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import read_json_or, write_json_atomic, write_text_atomic
from pipeline.core.meshio import Mesh, MeshIOError, read_mesh, read_points, write_mesh
from pipeline.core.sim3 import Sim3

log = logging.getLogger(__name__)

# the sparse points are scored in the objects' box grown by this fraction of its diagonal
CROP_MARGIN = 0.05
# prediction hidden deeper than this fraction of the diagonal behind the truth in every training
# view lies inside an object (its share is reported; it counts in the accuracy)
HIDDEN_MARGIN = 0.02
# a true sample is seen when its depth is within this fraction of the diagonal
SEEN_TOLERANCE = 0.005
THRESHOLDS = {"1pct": 0.01, "05pct": 0.005}  # F-score distances, fractions of the box diagonal
PICTURE = "geometry.png"
MESH = "mesh.ply"

PROTOCOL = {
    "surface": (
        "the file nerflab export --mesh writes at the eval's resolution (iso-surface of the run's "
        "density at ln 2 / h, only the faces a training view sees, the largest pieces holding "
        f"{ExportConfig().keep_area:.0%} of that area), mapped into the truth's frame"
    ),
    "crop": "none: the whole file is scored",
    "accuracy": (
        "distance from samples of the whole file to the nearest true triangle (objects and "
        "background)"
    ),
    "completeness": (
        "distance from samples of the true objects' surface seen by a training camera (synth "
        f"depth within {SEEN_TOLERANCE:.1%} of the diagonal) to the nearest predicted triangle"
    ),
    "chamfer_l1": "(mean accuracy + mean completeness) / 2, truth units",
    "fscore": "2PR/(P+R) at 1% and 0.5% of the true objects' box diagonal",
    "normal_consistency": "mean |n . n_nearest| over both sample sets (face normals)",
    "frame": "the truth's; a run on recovered poses is mapped by the pose stage's Sim(3)",
}


@dataclass(frozen=True)
class GeometryConfig:
    """How the eval stage scores geometry (``resolution = 0``: not at all)."""

    # grid samples along the longest side of the run's box (its cost:
    # docs/results/refactored-modules.md#pipelineevalgeometry)
    resolution: int = 160
    n_samples: int = 100_000  # points drawn by area on each surface
    seed: int = 0  # the samples' random draw
    picture_px: int = 320  # side of each panel of the error picture


class Truth(NamedTuple):
    synth_dir: Path
    objects: Mesh  # the meshes of role "object", one mesh
    every: Mesh  # objects and background
    true_from_model: Sim3 | None  # the run's frame -> the truth's (None: the same frame)
    pose_dir: Path | None  # the pose dataset the run was trained on, if any


class NotScored(NerflabError):
    """Why the geometry of a run cannot be scored (``str`` of it is the reason)."""


def true_meshes(synth_dir: Path) -> tuple[Mesh, Mesh]:
    """``(objects, objects + background)`` of a synth dataset; :class:`NotScored` when they are not
    there."""
    meta = read_json_or(synth_dir / "meta.json", {})
    specs = (meta.get("scene") or {}).get("meshes")
    if meta.get("stage") != "synth" or not specs:
        raise NotScored(f"{synth_dir} is not a synth dataset (no meta.json naming its meshes)")
    objects, every = [], []
    for i, spec in enumerate(specs):
        path = synth_dir / "meshes" / f"mesh_{i}.ply"
        try:
            m = read_mesh(path)
        except MeshIOError as e:
            raise NotScored(f"the true mesh is missing or unreadable: {e}") from e
        every.append(m)
        if spec.get("role", "object") == "object":
            objects.append(m)
    if not objects:
        raise NotScored(f"{synth_dir}: no mesh of role 'object'")
    return gm.concatenate(objects), gm.concatenate(every)


def find_truth(meta: dict, stages: dict, truth_dir: Path | None = None) -> Truth:
    """The true meshes of a run (``meta``: its meta.json; ``stages``:
    :func:`pipeline.eval.evaluation.lineage`) and the map of its frame into theirs;
    :class:`NotScored` with the reason when there are none."""
    data_dir = Path(meta.get("data_dir", ""))
    dmeta = read_json_or(data_dir / "meta.json", {})
    pose_dir = data_dir if dmeta.get("stage") == "pose" else None
    synth_dir = (
        truth_dir
        if truth_dir is not None
        and read_json_or(truth_dir / "meta.json", {}).get("stage") == "synth"
        else None
    )
    if synth_dir is None:
        sy = stages.get("synth") or {}
        if not sy.get("data_dir"):
            raise NotScored(
                "no true meshes: the run's data has no synth lineage (a user's capture, or data "
                "from elsewhere)"
            )
        synth_dir = Path(sy["data_dir"])
    objects, every = true_meshes(synth_dir)
    sim = None
    if pose_dir is not None and synth_dir.resolve() != pose_dir.resolve():
        if not dmeta.get("sim3_true_from_recon"):
            raise NotScored(
                "the run was trained on recovered poses and the pose stage found no Sim(3) to "
                "the truth"
            )
        sim = Sim3.from_dict(dmeta["sim3_true_from_recon"])
    return Truth(synth_dir, objects, every, sim, pose_dir)


def _training_depths(synth_dir: Path):
    """Yield ``(world_from_cam, cam, z_depth [h, w])`` of every training view of a synth dataset
    with a depth map."""
    t = read_json_or(synth_dir / "transforms.json", {})
    names = set(t.get("train_filenames") or [f["file_path"] for f in t.get("frames", [])])
    for f in t.get("frames", []):
        depth = read_frame_depth(synth_dir, f, t) if f["file_path"] in names else None
        if depth is None:
            continue
        h, w = depth.shape
        yield (
            np.asarray(f["transform_matrix"], np.float64),
            intrinsics_from_json(t, f, w, h, str(synth_dir)),
            depth,
        )


def _project(points: np.ndarray, pose: np.ndarray, cam, depth: np.ndarray):
    """``(idx, z, d)``: the points that land in the image, their z-depth and the true z-depth at
    their pixel."""
    uv, z = project_opengl(points, pose, cam)
    col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    idx = np.flatnonzero(
        (z > 0) & (col >= 0) & (row >= 0) & (col < depth.shape[1]) & (row < depth.shape[0])
    )
    return idx, z[idx], depth[row[idx].astype(np.int64), col[idx].astype(np.int64)]


def seen_mask(points: np.ndarray, synth_dir: Path, tolerance: float) -> np.ndarray:
    """``[n]`` bool: the points of the true surface a training camera sees (z within ``tolerance``
    of its exact depth there); all of them when the dataset has no depth maps."""
    seen = np.zeros(len(points), bool)
    n_views = 0
    for pose, cam, depth in _training_depths(synth_dir):
        idx, z, d = _project(points, pose, cam, depth)
        seen[idx[(d > 0) & (np.abs(d - z) <= tolerance)]] = True
        n_views += 1
    return seen if n_views else np.ones(len(points), bool)


def observed_mask(points: np.ndarray, synth_dir: Path, margin: float) -> np.ndarray:
    """``[n]`` bool: the points some training camera could see, i.e. not hidden more than ``margin``
    behind the true surface in every view that frames them (the inside of an object never is; a
    floater in front of it, or in front of the background, is); all of them when the dataset has no
    depth maps."""
    framed = np.zeros(len(points), bool)
    observed = np.zeros(len(points), bool)
    for pose, cam, depth in _training_depths(synth_dir):
        idx, z, d = _project(points, pose, cam, depth)
        framed[idx] = True
        observed[idx[(d == 0) | (z <= d + margin)]] = True
    return observed | ~framed


def pose_sparse_points(pose_dir: Path) -> np.ndarray | None:
    """``[n, 3]`` the pose stage's sparse points in its output frame (None when it kept none)."""
    t = read_json_or(pose_dir / "transforms.json", {})
    ply = pose_dir / "colmap" / "sparse" / "0" / "points3D.ply"
    if "applied_transform" not in t or not ply.is_file():
        return None
    try:
        p = read_points(ply)
    except MeshIOError:
        return None
    m = np.asarray(t["applied_transform"], np.float64)
    return float(t["applied_scale"]) * (p @ m[:3, :3].T + m[:3, 3])


def sparse_accuracy(
    truth: Truth, lo: np.ndarray, hi: np.ndarray, tau: dict[str, float]
) -> dict | None:
    """Accuracy (mean, p90, fraction within each ``tau``) of the sparse points inside ``[lo, hi]``
    (truth frame)."""
    if truth.pose_dir is None:
        return None
    p = pose_sparse_points(truth.pose_dir)
    if p is None or truth.true_from_model is None:
        return None
    p = truth.true_from_model.apply(p)
    inside = np.all((p >= lo) & (p <= hi), 1)
    d = gm.distance_to_mesh(p[inside], truth.every).distance if inside.any() else np.zeros(0)
    s = gm.distance_stats(d)
    out = {
        "n_points": len(p),
        "n_in_crop": int(inside.sum()),
        "accuracy_mean": s["mean"],
        "accuracy_p90": s["p90"],
    }
    out.update({f"within_{k}": float(np.mean(d < v)) if len(d) else None for k, v in tau.items()})
    return out


# --------------------------------------------------------------------------------------------
# The picture


def _view_basis(direction=(1.0, -1.2, 0.9), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``[3, 3]`` rows: right, up, towards the viewer (an orthographic camera looking down
    ``-direction``)."""
    back = np.asarray(direction, np.float64)
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(back, right), back])


def splat(
    points: np.ndarray,
    normals: np.ndarray,
    values: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    px: int,
    vmax: float,
) -> np.ndarray:
    """``[px, px, 3]`` an orthographic z-buffered splat (3x3 pixels per point) of ``points``
    coloured by ``values / vmax`` (viridis, clipped) and shaded by ``|n . view|``; white
    background."""
    from matplotlib import colormaps

    basis = _view_basis()
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    q_corners = corners @ basis.T
    q = points @ basis.T
    c0, span = q_corners.min(0), float((q_corners.max(0) - q_corners.min(0))[:2].max())
    u = ((q[:, 0] - c0[0]) / span * (px - 4) + 2).astype(np.int64)
    v = ((q_corners[:, 1].max() - q[:, 1]) / span * (px - 4) + 2).astype(np.int64)
    colour = colormaps["viridis"](np.clip(values / vmax, 0, 1))[:, :3]
    colour *= (0.35 + 0.65 * np.abs(normals @ basis[2]))[:, None]
    img = np.ones((px * px, 3))
    du, dv = np.meshgrid([-1, 0, 1], [-1, 0, 1])
    uu = np.clip(u[None] + du.reshape(-1, 1), 0, px - 1).ravel()
    vv = np.clip(v[None] + dv.reshape(-1, 1), 0, px - 1).ravel()
    pix = vv * px + uu
    depth = np.tile(-q[:, 2], 9)  # nearer to the viewer: smaller
    order = np.lexsort((depth, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    img[pix[first]] = np.tile(colour, (9, 1))[first]
    return img.reshape(px, px, 3)


def error_picture(
    pred: gm.SurfaceSamples,
    accuracy: np.ndarray,
    truth: gm.SurfaceSamples,
    completeness: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    tau: float,
    px: int,
) -> np.ndarray:
    """``[px, 2 px, 3]`` the prediction coloured by accuracy | the truth coloured by completeness
    (0 .. 2 tau)."""
    return np.concatenate(
        [
            splat(pred.points, pred.normals, accuracy, lo, hi, px, 2 * tau),
            splat(truth.points, truth.normals, completeness, lo, hi, px, 2 * tau),
        ],
        1,
    )


# --------------------------------------------------------------------------------------------
# Scoring a run


class Scored(NamedTuple):
    record: dict  # scores, thresholds, diagonal, seen and hidden fractions
    pred: gm.SurfaceSamples  # samples of the prediction
    accuracy: np.ndarray  # [n_P] their distance to the truth
    truth: gm.SurfaceSamples  # samples of the true objects' seen surface
    completeness: np.ndarray  # [n_T] their distance to the prediction


def score_surface(pred: Mesh, truth: Truth, cfg: GeometryConfig = GeometryConfig()) -> Scored:
    """The scores of the module docstring of the whole of ``pred`` (a mesh in the truth's frame:
    the file an export wrote, mapped by ``truth.true_from_model`` where there is one)."""
    obj_lo, obj_hi = truth.objects.vertices.min(0), truth.objects.vertices.max(0)
    diag = float(np.linalg.norm(obj_hi - obj_lo))
    tau = {k: f * diag for k, f in THRESHOLDS.items()}
    pred_s = gm.sample_surface(pred, cfg.n_samples, cfg.seed)
    hidden = ~observed_mask(pred_s.points, truth.synth_dir, HIDDEN_MARGIN * diag)
    truth_s = gm.sample_surface(truth.objects, cfg.n_samples, cfg.seed + 1)
    seen = seen_mask(truth_s.points, truth.synth_dir, SEEN_TOLERANCE * diag)
    truth_s = gm.SurfaceSamples(truth_s.points[seen], truth_s.normals[seen])
    scores, acc, comp = gm.compare_surfaces(pred_s, truth_s, pred, truth.every, tau)
    record = {
        "scores": scores,
        "thresholds": tau,
        "diagonal": diag,
        "truth_dir": str(truth.synth_dir),
        "truth_seen_fraction": float(seen.mean()),
        "prediction_hidden_fraction": float(hidden.mean()),
        "n_faces_scored": len(pred.faces),
        "n_samples": cfg.n_samples,
        "protocol": PROTOCOL,
    }
    return Scored(record, pred_s, acc, truth_s, comp)


def score_geometry(
    run_dir: Path,
    meta: dict,
    stages: dict,
    out_dir: Path | None,
    cfg: GeometryConfig = GeometryConfig(),
    truth_dir: Path | None = None,
) -> dict:
    """The geometry record of a run: ``{"scores", "sparse_points", "protocol", "export", "seconds",
    "picture", "mesh"}``, with the picture and the exported mesh (truth frame; the file scored)
    written into ``out_dir``. Raises :class:`NotScored`."""
    if cfg.resolution <= 0:
        raise NotScored("geometry scoring was turned off")
    t0 = time.perf_counter()
    truth = find_truth(meta, stages, truth_dir)
    try:
        surface, info = export_mesh(
            open_run(run_dir), ExportConfig(resolution=cfg.resolution, colour="none")
        )
    except ExportError as e:
        raise NotScored(f"the run has no surface to score: {e}") from e
    pred = Mesh(surface.vertices, surface.faces)
    if truth.true_from_model is not None:
        pred = gm.transform(pred, truth.true_from_model)
    if len(pred.faces) == 0:
        raise NotScored("the run's exported surface has no faces")
    s = score_surface(pred, truth, cfg)
    obj_lo, obj_hi = truth.objects.vertices.min(0), truth.objects.vertices.max(0)
    margin = CROP_MARGIN * s.record["diagonal"]
    record = {
        **s.record,
        "sparse_points": sparse_accuracy(
            truth, obj_lo - margin, obj_hi + margin, s.record["thresholds"]
        ),
        "mapped_by_sim3": truth.true_from_model is not None,
        "export": {
            **info,
            "resolution": cfg.resolution,
            "command": f"nerflab export RUN --mesh OUT --resolution {cfg.resolution} --colour none",
        },
    }
    if out_dir is not None:
        tau = s.record["thresholds"]["1pct"]
        imageio.write_png(
            out_dir / PICTURE,
            error_picture(
                s.pred, s.accuracy, s.truth, s.completeness, obj_lo, obj_hi, tau, cfg.picture_px
            ),
        )
        write_mesh(out_dir / MESH, pred.vertices, pred.faces)
        record.update({"picture": PICTURE, "mesh": MESH})
    record["seconds"] = time.perf_counter() - t0
    return record


SUMMARY_KEYS = (
    "chamfer_l1",
    "fscore_1pct",
    "fscore_05pct",
    "accuracy_mean",
    "completeness_mean",
    "normal_consistency",
)


def summary_fields(record: dict | None) -> dict:
    """The headline geometry numbers of a record (all None when geometry was not scored)."""
    s = (record or {}).get("scores") or {}
    sp = (record or {}).get("sparse_points") or {}
    return {**{k: s.get(k) for k in SUMMARY_KEYS}, "sparse_accuracy_mean": sp.get("accuracy_mean")}


# --------------------------------------------------------------------------------------------
# The table over many runs (make batch, make geometry-table)

TABLE_KEYS = (
    "run",
    "scene",
    "preset",
    "poses",
    "psnr",
    "chamfer_l1",
    "fscore_1pct",
    "fscore_05pct",
    "normal_consistency",
    "accuracy_mean",
    "completeness_mean",
    "sparse_accuracy_mean",
    "geometry_note",
)


def _round(v, nd: int):
    return None if v is None else round(float(v), nd)


def geometry_rows(root: str | Path) -> list[dict]:
    """One row per ``eval-*/metrics.json`` below ``root``: PSNR beside the geometry scores (or why
    not scored)."""
    root = Path(root)
    rows = []
    for m in sorted(root.glob("**/eval-*/metrics.json")):
        j = read_json_or(m, {})
        s, g = j.get("summary") or {}, j.get("geometry") or {}
        f = summary_fields(g)
        rows.append(
            {
                "run": str(m.parent.parent.relative_to(root)),
                "scene": ((j.get("stages") or {}).get("synth") or {}).get("scene"),
                "preset": j.get("preset"),
                "poses": m.parent.name.split("-")[-1],
                "psnr": _round(s.get("psnr"), 2),
                **{k: _round(f[k], 4) for k in f},
                "geometry_note": g.get("not_scored") or "",
            }
        )
    return rows


def write_geometry_table(root: str | Path, out: str | Path | None = None) -> list[dict]:
    """``geometry.{csv,json,md}`` in ``out`` (default ``root``) from :func:`geometry_rows`; the
    rows."""
    rows = geometry_rows(root)
    out = Path(out or root)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(TABLE_KEYS))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "geometry.csv", buf.getvalue())
    write_json_atomic(out / "geometry.json", rows)
    md = ["| " + " | ".join(TABLE_KEYS) + " |", "|" + "---|" * len(TABLE_KEYS)]
    md += [
        "| " + " | ".join("" if r[k] is None else str(r[k]) for k in TABLE_KEYS) + " |"
        for r in rows
    ]
    write_text_atomic(out / "geometry.md", "\n".join(md) + "\n")
    return rows
