"""The pose stage: recover cameras with COLMAP and, where the truth is known, score them.

Input: a synth dataset (``transforms.json`` with true poses: used for scoring only, and for the
intrinsics with ``intrinsics="known"``) or any folder of PNG/JPG images; optionally a truth kept
apart (``truth_dir``: the true cameras of the same views, matched by file stem, to score only).

Output (``OUT``), a dataset the nerf stage reads unchanged (what other tools read in it as their
own: :mod:`pipeline.pose.output`)::

    transforms.json   recovered OpenGL camera-to-world poses of the registered views, intrinsics,
                      split lists, aabb from the sparse points, applied_transform / applied_scale
    meta.json         config, timings, versions, unregistered views, the Sim(3) to the truth
    pose_report.json  what SfM found; per-view errors against the truth (when the truth exists)
    images/, masks/   copies of the input images (and masks) the poses belong to
    colmap/           database.db, sparse/0/{cameras,images,points3D}.bin, text/, points3D.ply
    sparse_pc.ply, train_list.txt, val_list.txt, validation_list.txt, test_list.txt (nerfstudio)

Normalisation: with ``p_colmap`` a point in COLMAP's frame, the output frame is
``p = applied_scale * (applied_transform @ [p_colmap, 1])``: ``applied_transform = [R | -R c]``
rotates the mean camera up vector onto +Z (our world up) about ``c``, the cameras' mean centre, and
``applied_scale`` puts the farthest camera at distance 1
(:func:`pipeline.pose.output.normalisation`).

Entry points: :func:`run_pose` and :func:`report_table`. The camera model, undistortion,
blurry-frame and pose-confidence options are documented in :class:`pipeline.pose.config.PoseConfig`.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline.core.conventions import Pinhole
from pipeline.core.distortion import CameraError, Distortion, check_invertible
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    package_versions,
    refuse_non_directory,
    write_json_atomic,
)
from pipeline.pose import confidence as conf
from pipeline.pose.colmap import (
    CameraSpec,
    Component,
    Reconstruction,
    SfmOptions,
    SfmResult,
    camera_spec_from_pinhole,
    pycolmap_version,
    refine_camera,
    remap,
    retriangulate,
    run_sfm,
    write_models,
)
from pipeline.pose.config import HELP, PoseConfig, PoseError
from pipeline.pose.inputs import Frame, PoseInput, prepare_input
from pipeline.pose.output import Normalised, normalise, write_dataset
from pipeline.pose.truth import (
    confidence_against_truth,
    intrinsics_errors,
    score_against_truth,
    truth_camera,
)
from pipeline.pose.working import camera_groups, working_folder

log = logging.getLogger(__name__)


def main_component(result: SfmResult, inp: PoseInput, cfg: PoseConfig) -> Component:
    """The largest reconstruction, refused when it split or registered too few of the views."""
    comps = [c for c in result.components if c.poses]
    if not comps:
        raise PoseError(
            f"{inp.data_dir}: COLMAP registered no views ({cfg.mapper} mapper, "
            f"{result.n_verified_pairs} "
            f"verified image pairs); {HELP}"
        )
    main = comps[0]
    others = [len(c.poses) for c in comps[1:] if len(c.poses) >= 3]
    if others:
        raise PoseError(
            f"{inp.data_dir}: the reconstruction split into {1 + len(others)} components "
            f"(sizes {[len(main.poses)] + others}); {HELP}"
        )
    names = inp.names
    unregistered = unregistered_names(main, names)
    rate = registration_rate(main, names)
    if rate < cfg.min_registered:
        raise PoseError(
            f"{inp.data_dir}: only {len(main.poses)} of {len(names)} views registered "
            f"({rate:.0%} < {cfg.min_registered:.0%}); unregistered: {unregistered[:10]}"
            f"{' ...' if len(unregistered) > 10 else ''}; {HELP}"
        )
    return main


def unregistered_names(main: Component, names: list[str]) -> list[str]:
    return [n for n in names if n not in main.poses]


def registration_rate(main: Component, names: list[str]) -> float:
    return len(main.poses) / len(names)


def pinhole_from_colmap_camera(camera: dict) -> Pinhole:
    """A COLMAP camera (PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV) as a
    :class:`Pinhole` carrying its distortion."""
    p, model = camera["params"], camera["model"]
    single = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if single else (p[0], p[1], p[2], p[3])
    return Pinhole(
        fx, fy, cx, cy, camera["width"], camera["height"], Distortion.from_colmap(model, p)
    )


_MODEL_OF = {
    "auto": None,
    "pinhole": "PINHOLE",
    "simple_radial": "SIMPLE_RADIAL",
    "radial": "RADIAL",
    "opencv": "OPENCV",
}
# the lenses refined from the PINHOLE reconstruction when asked for by name (kept as asked)
_REFINED_WHEN_ASKED = {"radial": "RADIAL", "opencv": "OPENCV"}


def initial_camera(inp: PoseInput, cfg: PoseConfig) -> CameraSpec:
    """The shared camera of the first map: known intrinsics fixed (their distortion too), else the
    asked-for model estimated (PINHOLE first for ``auto``).

    Raises:
        PoseError: known intrinsics that the asked-for model cannot hold, naming transforms.json.
    """
    model = _MODEL_OF[cfg.camera_model]
    k = inp.intrinsics
    if k is None:
        # one focal length (square pixels, as every phone and camera has): a free aspect ratio
        # drifts on small captures (docs/results/pipeline-modules.md#pose-camera-model); OPENCV
        # and RADIAL are refined after (see choose_camera_model)
        return CameraSpec("SIMPLE_RADIAL" if model == "SIMPLE_RADIAL" else "SIMPLE_PINHOLE")
    if getattr(k.distortion, "fisheye", False):
        raise PoseError(
            f"{inp.data_dir / 'transforms.json'}: a fisheye camera (OPENCV_FISHEYE): the pose "
            "stage maps pinhole cameras with OpenCV radial-tangential distortion only; undistort "
            "the images first"
        )
    try:
        if model is None or (model == "OPENCV" and not k.distortion.is_identity):
            return camera_spec_from_pinhole(k)
        if not k.distortion.is_identity:
            raise ValueError(
                f"camera_model={cfg.camera_model!r} would drop the known distortion "
                f"{k.distortion.as_json()}; use 'auto' or 'opencv'"
            )
        return camera_spec_from_pinhole(k, model, refine_extra=model != "PINHOLE")
    except ValueError as e:
        raise PoseError(f"{inp.data_dir / 'transforms.json'}: {e}") from e


def choose_camera_model(
    result: SfmResult, inp: PoseInput, cfg: PoseConfig, spec: CameraSpec
) -> tuple[list[Component], CameraSpec, dict]:
    """The camera model from the data (without known intrinsics): ``radial`` and ``opencv`` refine
    that lens (RADIAL: k1, k2 and one focal length; OPENCV: k1, k2, p1, p2 and the focal lengths) by
    bundle adjustment of the PINHOLE reconstruction over the same observations
    (:func:`~pipeline.pose.colmap.refine_camera`) and keep it; ``auto`` refines both, and keeps the
    better only when the mean reprojection error drops by at least ``distortion_gain``. The kept
    lens's points are then triangulated again and bundle-adjusted once more
    (:func:`~pipeline.pose.colmap.retriangulate`; kept when it registers every view the refinement
    had). Returns the components kept (the refined one replaces the main component), the camera the
    second mapper uses (the refined lens, fixed) and the record of the choice."""
    choice = {
        "requested": cfg.camera_model,
        "model": spec.model,
        "fixed": not (spec.refine_focal or spec.refine_extra),
    }
    if inp.intrinsics is not None:
        choice["reason"] = (
            "known intrinsics from transforms.json, kept fixed"
            if cfg.camera_model == "auto"
            else f"asked for {cfg.camera_model}, starting from the known intrinsics (focal fixed)"
        )
        return result.components, spec, choice
    asked = _REFINED_WHEN_ASKED.get(cfg.camera_model)
    if cfg.camera_model != "auto" and asked is None:
        choice["reason"] = f"asked for {cfg.camera_model}"
        return result.components, spec, choice
    base = next((c for c in result.components if c.poses), None)
    if base is None or base.rec is None:
        choice["reason"] = "nothing registered with PINHOLE: no distortion to refine"
        return result.components, spec, choice
    ea = base.mean_reprojection_error
    fewest = min(base.views_per_camera(), default=0)
    if base.cameras and fewest < MIN_VIEWS_PER_LENS:
        choice["reason"] = (
            f"a camera with {fewest} registered view(s) (fewer than {MIN_VIEWS_PER_LENS}) cannot "
            "pin down a lens: PINHOLE kept"
        )
        return result.components, spec, choice
    refined, errors = {}, {"PINHOLE": ea}
    models = (asked,) if asked else ("RADIAL", "OPENCV")
    log.info("pose: the lens: %s refined from the pinhole map", " and ".join(models))
    for model in models:
        refined[model], seconds = refine_camera(result, base, model)
        result.timings[f"refine_{model.lower()}_s"] = seconds
        errors[model] = refined[model].mean_reprojection_error
    # RADIAL (one focal length, k1, k2) unless OPENCV's two focal lengths and tangential terms fit
    # materially better: more parameters than the data pins down trade focal length against
    # distortion
    best = asked or (
        "OPENCV" if errors["OPENCV"] <= (1 - cfg.opencv_gain) * errors["RADIAL"] else "RADIAL"
    )
    eb = errors[best]
    folds = _folding_camera(refined[best])
    keep = folds is None and (asked is not None or eb <= (1 - cfg.distortion_gain) * ea)
    d = Distortion.from_colmap(best, refined[best].camera["params"])
    choice.update(
        model=best if keep else "PINHOLE",
        distortion_refined=d.as_json(),
        mean_reprojection_error_px=errors,
        reason=(
            f"{best} refined by bundle adjustment gives a mean reprojection error of {_px(eb)} "
            f"against {_px(ea)} for PINHOLE ({eb / ea - 1:+.0%})"
            + (
                f"; asked for {cfg.camera_model}"
                if asked
                else f" (OPENCV {_px(errors['OPENCV'])}: kept over RADIAL only "
                f"{cfg.opencv_gain:.0%} lower); "
                f"distortion is kept when the error drops by at least {cfg.distortion_gain:.0%}: "
                f"{'kept' if keep else 'not kept'}"
            )
            + (f"; not kept: {folds}" if folds else "")
        ),
    )
    if not keep:
        return result.components, spec, choice
    # the points again with the chosen lens, and one more bundle adjustment (colmap.retriangulate)
    polished, choice["retriangulated"] = _retriangulated(result, refined[best])
    if polished is not refined[best]:
        choice["refined_in_place"] = {
            "focal_px": refined[best].mean_focal_px,
            "distortion": d.as_json(),
            "mean_reprojection_error_px": eb,
        }
        choice["distortion_refined"] = Distortion.from_colmap(
            best, polished.camera["params"]
        ).as_json()
        refined[best] = polished
    comps = [refined[best]] + [c for c in result.components if c is not base]
    return (
        comps,
        CameraSpec(
            best, tuple(refined[best].camera["params"]), refine_focal=False, refine_extra=False
        ),
        choice,
    )


MIN_VIEWS_PER_LENS = 5  # auto refines a lens only when every camera has this many views


def _folding_camera(comp: Component) -> str | None:
    """Why one of ``comp``'s cameras has a lens that folds over its image (None when none does)."""
    for c in [comp.camera, *comp.cameras.values()]:
        k = pinhole_from_colmap_camera(c)
        try:
            check_invertible(k, k.distortion, "the refined lens")
        except CameraError as e:
            return str(e)
    return None


def _retriangulated(result: SfmResult, comp: Component) -> tuple[Component, str]:
    """``comp`` retriangulated and bundle-adjusted with its own lens, and what was done; ``comp``
    itself when COLMAP fails or the result loses a view (the refinement in place then stands)."""
    try:
        polished, result.timings["retriangulate_s"] = retriangulate(result, comp)
    except (ValueError, RuntimeError) as e:
        return comp, f"not kept: COLMAP failed ({e})"
    if polished.poses.keys() != comp.poses.keys():
        return comp, f"not kept: it registered {len(polished.poses)} of the {len(comp.poses)} views"
    return polished, "points triangulated again with the refined lens, then bundle-adjusted"


def _px(e: float | None) -> str:
    return "n/a" if e is None else f"{e:.3f} px"


def reconstruct(
    inp: PoseInput, cfg: PoseConfig, work: Path, image_dir: Path | None = None
) -> Reconstruction:
    """Extract, match and map (:func:`run_sfm`) the images of ``image_dir`` (default: where they
    lie), one camera per :func:`~pipeline.pose.working.camera_groups` group; choose the camera
    model, then check the poses against the database's matches and fall back to the other mapper
    when the chosen one fails the check."""
    spec = initial_camera(inp, cfg)
    result = run_sfm(
        image_dir or inp.sfm_dir,
        inp.names,
        work,
        SfmOptions(
            mapper=cfg.mapper,
            matcher=cfg.matcher,
            intrinsics=inp.intrinsics,
            seed=cfg.seed,
            camera=spec,
            max_image_size=cfg.sfm_max_side,
            groups=tuple(camera_groups({n: inp.headers[n] for n in inp.names if n in inp.headers})),
        ),
    )
    comps, spec, choice = choose_camera_model(result, inp, cfg, spec)
    choice["chosen"] = choice["model"]  # the name the capture study reads
    if not cfg.confidence:
        main = main_component(SfmResult(comps, n_verified_pairs=result.n_verified_pairs), inp, cfg)
        if comps is not result.components:
            write_models(comps, work / "sparse")
        return Reconstruction(result, main, cfg.mapper, choice, None, {cfg.mapper: main})
    other = "incremental" if cfg.mapper == "global" else "global"
    mains, errors = {}, {}
    log.info("pose: the %s mapper on the same matches, for the truth-free check", other)
    try:
        several = bool(comps) and len(comps[0].views_per_camera()) > 1
        fixed_lens = spec.params is not None and inp.intrinsics is None
        other_comps, seconds = remap(
            result, other, spec, comps[0].rec if several and fixed_lens else None
        )
        result.timings[f"map_{other}_s"] = seconds
    except RuntimeError as e:  # the check goes on with the one reconstruction it has
        other_comps, errors[other] = [], PoseError(f"the {other} mapper failed: {e}")
    by_mapper = {cfg.mapper: comps, other: other_comps}
    for m, cs in by_mapper.items():
        try:
            mains[m] = main_component(
                SfmResult(cs, n_verified_pairs=result.n_verified_pairs),
                inp,
                dataclasses.replace(cfg, mapper=m),
            )
        except PoseError as e:
            errors.setdefault(m, e)
    if not mains:
        raise errors[cfg.mapper]
    n = len(inp.names)
    t0 = time.perf_counter()
    assessed = {
        m: conf.assess(m, c.poses, c.pairs, c.mean_focal_px, n, cfg.check) for m, c in mains.items()
    }
    kept, why = _keep(cfg.mapper, other, assessed, errors)
    alt = other if kept == cfg.mapper else cfg.mapper
    agreement = (
        conf.mapper_agreement(mains[kept].poses, mains[alt].poses, cfg.seed) if alt in mains else {}
    )
    verdicts = conf.verdicts(assessed[kept], assessed.get(alt), agreement, cfg.check)
    result.timings["confidence_check_s"] = time.perf_counter() - t0
    if kept != cfg.mapper:
        log.warning("%s: %s", inp.data_dir, why)
    write_models(by_mapper[kept], work / "sparse")
    table = confidence_record(cfg, kept, alt, why, assessed, errors, mains, agreement, verdicts)
    return Reconstruction(result, mains[kept], kept, choice, table, mains)


def _keep(
    asked: str, other: str, assessed: dict[str, conf.Assessment], errors: dict[str, PoseError]
) -> tuple[str, str]:
    """The mapper whose reconstruction is kept, and why (truth-free)."""
    if asked not in assessed:
        return (
            other,
            f"the {asked} mapper's reconstruction was refused ({errors[asked]}); the {other} "
            "mapper's is kept",
        )
    a = assessed[asked]
    if a.passed:
        return asked, (
            f"the {asked} mapper passes the check ({a.n_trusted} of {a.n_views} views trusted)"
        )
    if other not in assessed:
        return asked, (
            f"the {asked} mapper fails the check ({a.n_trusted} of {a.n_views} views trusted) and "
            f"the {other} mapper's reconstruction was refused ({errors[other]}); the {asked} "
            "mapper's is kept"
        )
    b = assessed[other]
    best = conf.better(a, b)
    return best.mapper, (
        f"the {asked} mapper fails the check ({a.n_trusted} of {a.n_views} views trusted, median "
        f"epipolar agreement {a.median_agreement:.0%}); the {other} mapper has {b.n_trusted} "
        f"trusted (median {b.median_agreement:.0%}): the {best.mapper} mapper's reconstruction is "
        "kept"
    )


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def confidence_record(
    cfg: PoseConfig,
    kept: str,
    alt: str,
    why: str,
    assessed: dict[str, conf.Assessment],
    errors: dict[str, PoseError],
    mains: dict[str, Component],
    agreement: dict[str, dict],
    verdicts: dict[str, dict],
) -> dict:
    """pose_report.json ``confidence``: the decision, each mapper's summary and one row per
    registered view."""
    a = assessed[kept]
    rows = []
    for name, v in a.views.items():
        st = mains[kept].views.get(name)
        ag = agreement.get(name, {})
        other_view = assessed[alt].views.get(name, {}) if alt in assessed else {}
        rows.append(
            {
                "name": name,
                "verdict": verdicts[name]["verdict"],
                "reason": verdicts[name]["reason"],
                "epipolar_agreement": v["agreement"],
                "n_pairs": v["n_pairs"],
                "n_matches": v["n_matches"],
                "n_points3D": st.n_points3D if st else None,
                "mean_track_length": _num(st.mean_track_length) if st else None,
                "mean_reprojection_error_px": _num(st.mean_reprojection_error_px) if st else None,
                f"{alt}_epipolar_agreement": other_view.get("agreement"),
                f"{alt}_rotation_diff_deg": ag.get("rotation_diff_deg"),
                f"{alt}_centre_diff": ag.get("centre_diff"),
            }
        )
    flagged = [r["name"] for r in rows if r["verdict"] == "flagged"]
    return {
        "enabled": True,
        "method": "epipolar agreement of the database's verified matches with the recovered "
        "poses, and the other mapper on the same database (pipeline/pose/confidence.py)",
        "thresholds": asdict(cfg.check),
        "requested_mapper": cfg.mapper,
        "kept_mapper": kept,
        "fallback": kept != cfg.mapper,
        "decision": why,
        "verdict": "trusted" if a.passed else "flagged",
        "mappers": {m: s.summary() for m, s in assessed.items()}
        | {m: {"mapper": m, "refused": str(e)} for m, e in errors.items()},
        "n_trusted": len(rows) - len(flagged),
        "n_flagged": len(flagged),
        "flagged": flagged,
        "distrusted": cfg.distrusted,
        "views": rows,
    }


def sfm_report(
    inp: PoseInput, cfg: PoseConfig, result: SfmResult, main: Component, registered: list[Frame]
) -> dict:
    """pose_report.json without the scores against the truth: what SfM found and how long it
    took."""
    names = inp.names
    keypoints = list(result.n_keypoints.values())
    return {
        "stage": "pose",
        "data_dir": str(inp.data_dir.resolve()),
        "config": asdict(cfg),
        "n_views": len(names),
        "n_registered": len(registered),
        "registration_rate": registration_rate(main, names),
        "unregistered": unregistered_names(main, names),
        "n_points3D": len(main.points),
        "mean_reprojection_error_px": main.mean_reprojection_error,
        "mean_track_length": float(main.track_lengths.mean()) if len(main.track_lengths) else 0.0,
        "n_verified_pairs": result.n_verified_pairs,
        "keypoints_per_image_median": float(np.median(keypoints)) if keypoints else None,
        "camera": main.camera,
        "timings": dict(result.timings),
    }


def output_meta(
    inp: PoseInput, cfg: PoseConfig, report: dict, result: SfmResult, norm: Normalised
) -> dict:
    """meta.json: config, lineage, the box, timings, versions and the Sim(3) to the truth."""
    lo, hi = norm.aabb_lo, norm.aabb_hi
    truth = report.get("truth", {})
    c = report.get("confidence") or {}
    return {
        "stage": "pose",
        "complete": True,
        "config": asdict(cfg),
        "input": str(inp.data_dir.resolve()),
        "input_fingerprint": (inp.meta or inp.truth_meta).get("fingerprint"),
        "truth": str(inp.truth_dir.resolve()) if inp.truth_dir is not None else None,
        "aabb": [lo.tolist(), hi.tolist()],
        "scene_radius": float(np.linalg.norm(hi - lo) / 2),
        "view_dependent": inp.meta.get("view_dependent"),
        "view_dependent_materials": inp.meta.get("view_dependent_materials"),
        "unregistered": report["unregistered"],
        "timings": report["timings"],
        "mapper": report.get("mapper"),
        "camera_model": report.get("camera_model"),
        "undistort": report.get("undistort"),
        "rejected_blurry": report.get("rejected_blurry"),
        "confidence": {
            k: c.get(k)
            for k in (
                "verdict",
                "kept_mapper",
                "fallback",
                "decision",
                "n_trusted",
                "n_flagged",
                "flagged",
                "distrusted",
            )
        }
        if c
        else {"enabled": False},
        "versions": {**package_versions(), "pycolmap": pycolmap_version()},
        "has_cuda": result.has_cuda,
        "sim3_true_from_recon": truth.get("sim3_true_from_recon"),
        "sim3_recon_from_true": truth.get("sim3_recon_from_true"),
        "colmap_model": "colmap/sparse/0 (COLMAP frame; apply applied_transform and applied_scale)",
    }


def run_pose(
    data_dir: str | Path,
    out_dir: str | Path,
    cfg: PoseConfig = PoseConfig(),
    truth_dir: str | Path | None = None,
) -> dict:
    """Run SfM on ``data_dir`` and write the recovered dataset to ``out_dir``; returns the report.

    ``out_dir`` is written atomically under its :func:`~pipeline.core.fsutil.directory_lock` (a
    second pose run into it is refused at once, naming the holder); an ``out_dir`` that is a file is
    refused before anything is read. Inputs SfM cannot pose are refused before COLMAP runs, saying
    what is wrong: no image, a single one, or views that are all the same picture (the camera did
    not move: there is no baseline).

    Args:
        data_dir: a synth dataset or a folder of PNG/JPG images.
        out_dir: the output dataset (the layout of the module docstring).
        cfg: the stage's settings.
        truth_dir: a dataset with the true cameras of the same views (matched by file stem), used
            only to score the poses and intrinsics (focal error in %, principal point error in px,
            k1 error), never to pose.

    Raises:
        PoseError: the inputs cannot be posed, or the result cannot be trusted (the message says why
            and what helps).
    """
    t_start = time.perf_counter()
    out_dir = refuse_non_directory(out_dir)
    with directory_lock(out_dir, "pose dataset"):
        return _pose_locked(Path(data_dir), out_dir, cfg, t_start, truth_dir)


def output_camera(inp: PoseInput, main: Component) -> Pinhole:
    """The camera of the dataset: the known one, else the reconstruction's (refused if its lens
    folds)."""
    cam = inp.intrinsics or pinhole_from_colmap_camera(main.camera)
    try:
        check_invertible(cam, cam.distortion, "the recovered camera")
    except CameraError as e:
        raise PoseError(
            f"{inp.data_dir}: {e}; a pinhole or simple_radial camera model avoids it"
        ) from e
    return cam


MIN_TRUSTED_SHARE = 0.5  # with distrusted="drop", fewer trusted views than this share: refused


def frame_cameras(
    inp: PoseInput, main: Component, delivered: list[Frame], cam: Pinhole
) -> dict[str, Pinhole]:
    """Each delivered view's camera when the views do not all share ``cam`` (several cameras:
    :func:`~pipeline.pose.working.camera_groups`), else ``{}``.

    Raises:
        PoseError: a recovered camera whose lens folds, naming the view.
    """
    if inp.intrinsics is not None or not main.cameras:
        return {}
    out = {}
    for fr in delivered:
        c = main.cameras.get(fr.name)
        if c is None or c == main.camera:
            continue
        k = pinhole_from_colmap_camera(c)
        try:
            check_invertible(k, k.distortion, f"the recovered camera of {fr.name}")
        except CameraError as e:
            raise PoseError(f"{inp.data_dir}: {e}; a pinhole camera model avoids it") from e
        out[fr.name] = k
    return out


def delivered_views(
    inp: PoseInput, rec: Reconstruction, cfg: PoseConfig
) -> tuple[list[Frame], set[str]]:
    """The registered views the dataset gets, and the names among them marked untrusted (``flag``).

    With ``drop``, the trusted views are delivered while they are a majority of the views
    (:data:`MIN_TRUSTED_SHARE`): a check that drops a few views must not throw away the many it
    trusts; fewer than ``min_registered`` of them is said in a warning.

    Raises:
        PoseError: with ``drop``, fewer than half of the views remain trusted.
    """
    registered = [fr for fr in inp.frames if fr.name in rec.main.poses]
    flagged = set(rec.confidence["flagged"]) if rec.confidence else set()
    if cfg.distrusted == "flag" or not flagged:
        return registered, flagged
    kept = [fr for fr in registered if fr.name not in flagged]
    n = len(inp.frames)
    if len(kept) < cfg.min_registered * n:
        log.warning(
            "%s: %d of %d views keep a trusted pose (%.0f%% < %.0f%%); dropped as distrusted: %s",
            inp.data_dir,
            len(kept),
            n,
            100 * len(kept) / n,
            100 * cfg.min_registered,
            sorted(flagged)[:10],
        )
    if len(kept) < MIN_TRUSTED_SHARE * n:
        names = sorted(flagged)
        rows = [r for r in rec.confidence["views"] if r["verdict"] == "flagged"]
        elsewhere = sum("mapper places it" in r["reason"] for r in rows)
        raise PoseError(
            f"{inp.data_dir}: only {len(kept)} of {n} views keep a trusted pose "
            f"({len(kept) / n:.0%}, not a majority): {len(rows) - elsewhere} have "
            f"matches that do not fit their pose and {elsewhere} are placed elsewhere by the other "
            f"mapper while the matches support both ({rec.confidence['decision']}); distrusted: "
            f"{names[:10]}{' ...' if len(names) > 10 else ''}; {HELP}, or keep them marked "
            "(distrusted='flag')"
        )
    return kept, set()


def _pose_locked(
    data_dir: Path, out_dir: Path, cfg: PoseConfig, t_start: float, truth_dir=None
) -> dict:
    """:func:`run_pose` once the lock of ``out_dir`` is held."""
    inp = prepare_input(data_dir, cfg, truth_dir)
    with atomic_directory(out_dir) as tmp:
        sources = {fr.name: fr.sfm_path for fr in inp.frames}
        image_dir, upright = working_folder(sources, inp.headers, tmp / "colmap" / "images")
        rec = reconstruct(inp, cfg, tmp / "colmap", image_dir)
        main = rec.main
        registered = [fr for fr in inp.frames if fr.name in main.poses]
        delivered, untrusted = delivered_views(inp, rec, cfg)
        norm = normalise(main, delivered, cfg, inp.data_dir)
        cam = output_camera(inp, main)
        cams = frame_cameras(inp, main, delivered, cam)
        write_dataset(tmp, inp, delivered, norm, cam, cfg.undistort, untrusted, cams, upright)
        if image_dir != inp.sfm_dir:
            shutil.rmtree(image_dir)  # the upright copies live on in images/
        report = sfm_report(inp, cfg, rec.result, main, registered)
        report.update(
            {
                "mapper": rec.mapper,
                "n_delivered": len(delivered),
                "dropped_distrusted": sorted(
                    {fr.name for fr in registered} - {fr.name for fr in delivered}
                ),
                "camera_model": rec.camera_choice,
                "undistort": {
                    "mode": cfg.undistort,
                    "applied": not cam.distortion.is_identity,
                    "distortion": cam.distortion.as_json(),
                },
                "blur": inp.blur,
                "rejected_blurry": inp.rejected,
                "confidence": rec.confidence or {"enabled": False},
            }
        )
        truth = score_against_truth(inp, delivered, norm.poses, cfg)
        if truth is not None:
            true_cam = truth_camera(inp)
            if true_cam is not None:
                truth["intrinsics"] = intrinsics_errors(cam, true_cam)
            check = confidence_against_truth(inp, rec, cfg)
            if check is not None:
                truth["confidence_check"] = check
            report["truth"] = truth
        report["timings"]["total_s"] = time.perf_counter() - t_start
        write_json_atomic(tmp / "pose_report.json", report)
        write_json_atomic(tmp / "meta.json", output_meta(inp, cfg, report, rec.result, norm))
    return report


def report_table(report: dict) -> str:
    """A short terminal table of the report."""
    lines = [
        f"registered {report['n_registered']}/{report['n_views']} views, {report['n_points3D']} "
        f"points, reprojection error {report['mean_reprojection_error_px']:.3f} px",
        "timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings"].items()),
    ]
    cm = report.get("camera_model")
    if cm:
        lines.append(f"camera: {cm.get('model')} ({cm.get('reason')})")
    if report.get("rejected_blurry"):
        lines.append(f"blurry, not posed: {[r['name'] for r in report['rejected_blurry']]}")
    c = report.get("confidence") or {}
    if c.get("enabled"):
        lines.append(
            f"confidence: {c['verdict']} ({c['n_trusted']} trusted, {c['n_flagged']} flagged, "
            f"{'dropped' if c['distrusted'] == 'drop' else 'kept, marked'}): {c['decision']}"
        )
        if c["flagged"]:
            lines.append(
                f"distrusted views: {c['flagged'][:12]}{' ...' if len(c['flagged']) > 12 else ''}"
            )
    t = report.get("truth")
    if t and t.get("aligned"):
        s = t["summary"]
        r, c = s["rotation_error_deg"], s["centre_error"]
        lines.append(
            f"vs truth: {s['n_correct']}/{s['n_views']} correct (rotation < "
            f"{t['thresholds']['rotation_deg']} deg, "
            f"centre < {t['thresholds']['centre_error_fraction']:.0%} of radius "
            f"{t['scene_radius']:.3g})"
        )
        lines.append(f"{'':14s}{'mean':>10s}{'median':>10s}{'max':>10s}")
        lines.append(f"{'rotation deg':14s}{r['mean']:10.3f}{r['median']:10.3f}{r['max']:10.3f}")
        lines.append(f"{'centre / rad':14s}{c['mean']:10.4f}{c['median']:10.4f}{c['max']:10.4f}")
        bad = [v["name"] for v in t["views"] if not v["correct"]]
        if bad:
            lines.append(f"failed views: {bad[:12]}{' ...' if len(bad) > 12 else ''}")
        ti = t.get("intrinsics")
        if ti:
            lines.append(
                f"intrinsics vs truth: focal {ti['focal_error_pct_xy']['x']:+.2f} % / "
                f"{ti['focal_error_pct_xy']['y']:+.2f} %, "
                f"principal point {ti['principal_point_error_px']:.2f} px, k1 "
                f"{ti['k1']['estimated']:.4f} "
                f"(true {ti['k1']['true']:.4f})"
            )
        cc = (
            (t.get("confidence_check") or {})
            .get("mappers", {})
            .get(t.get("confidence_check", {}).get("kept_mapper"))
        )
        if cc and "n_wrong" in cc:
            lines.append(
                f"check vs truth: flagged {cc['n_wrong_flagged']}/{cc['n_wrong']} wrong views and "
                f"{cc['n_right_flagged']}/{cc['n_right']} right ones"
            )
    return "\n".join(lines)
