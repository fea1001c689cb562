"""Regression benchmarks on small synthetic scenes (``nerflab bench``, ``make bench``).

A fixed suite (scenes, seeds, budgets sized for 2 CPU cores) runs synth -> pose -> train (``fast``,
fixed steps) -> eval and compares quality (test PSNR/SSIM, pose rotation error, Chamfer-L1 and
F-score@1% against the true meshes) and speed with the committed baselines in
``pipeline/benchmarks/baselines.json``. Times are compared as ratios to a fixed reference workload
run in the same invocation (the machine's speed drifts; ratios much less). The reference is timed
before and after the suite: when the two differ by more than the reference's own run-to-run spread
in the baselines (or :data:`REFERENCE_DRIFT_FLOOR`), the machine's speed changed during the run,
its time ratios cannot be trusted, and the comparison says so and fails. Tolerances come from the
run-to-run spread measured by ``--update`` (``--repeats``) with floors: a difference inside them is
noise, not a regression. Exit status 1 on any regression or drift.

The cases run as a batch of jobs (:mod:`pipeline.orchestrate.jobs`, :func:`run_suite_batch`), each
with every core of this machine, so still one at a time here; ``--workers 1`` runs them in this
process (:func:`run_suite`). :func:`compare` sets the result against the baselines.

    nerflab bench [--update [--repeats 3]] [--out runs/bench] [--workers 1]
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import time
from pathlib import Path

from nerf import config as C
from nerf.trainer import train
from pipeline.core.fsutil import write_json_atomic
from pipeline.eval.evaluation import run_eval
from pipeline.orchestrate import scene_batch as B
from pipeline.orchestrate.jobs import BatchConfig, Job, run_jobs
from pipeline.pose import PoseConfig, run_pose
from synth.dataset import RenderConfig, synthesize

BASELINE = Path(__file__).with_name("baselines.json")
# SfM needs about 256x256 to register every view; the NeRF trains on 2x downscaled images.
_CASE = {"res": 256, "views": 40, "spp": 32, "seed": 0, "steps": 400, "downscale": 2}
SUITE = [
    {"scene": "default", **_CASE},
    {"scene": "glossy", **_CASE},
    # The same scenes as data from elsewhere (Blender layout: no aabb, no meta.json, no pose stage):
    # every data-driven decision (bounds, view dependence, background) is made from the images.
    {"scene": "default", "layout": "blender", **_CASE},
    {"scene": "glossy", "layout": "blender", **_CASE},
    # The multi-scale benchmark (synth --multiscale: 4 scales, near and far cameras, the dolly),
    # trained on the true cameras; psnr and ssim are the means over the scales.
    {
        "scene": "default",
        "multiscale": True,
        **{**_CASE, "res": 128, "spp": 32, "steps": 1500, "downscale": 1},
    },
]
# metric: (direction, floor of the tolerance). direction +1: higher is better.
METRICS = {
    "psnr": (+1, 0.3),
    "ssim": (+1, 0.01),
    "pose_rot_deg": (-1, 0.15),
    "synth_ratio": (-1, 0.35),
    "pose_ratio": (-1, 0.35),
    "train_ratio": (-1, 0.35),
    "render_ratio": (-1, 0.35),
    "box_side": (-1, 0.05),
    # geometry against the true meshes (pipeline.eval.geometry; None for the foreign layouts, which
    # carry none)
    "chamfer_l1": (-1, 0.15),
    "fscore_1pct": (+1, 0.03),
    # multi-scale: the worst scale's PSNR and the dolly's flicker over the truth's
    "psnr_worst_scale": (+1, 0.3),
    "flicker_ratio": (-1, 0.1),
}
# compared relatively
RATIO_KEYS = {
    "synth_ratio",
    "pose_ratio",
    "train_ratio",
    "render_ratio",
    "box_side",
    "chamfer_l1",
}
# smallest tolerated relative change of the reference time during one suite
REFERENCE_DRIFT_FLOOR = 0.1


def reference_workload() -> float:
    """Seconds for a fixed mix of the suite's kinds of work (matmuls, gathers, elementwise)."""
    import torch

    g = torch.Generator().manual_seed(0)
    a = torch.randn(2048, 256, generator=g)
    w = torch.randn(256, 256, generator=g)
    table = torch.randn(1 << 18, 2, generator=g)
    idx = torch.randint(0, 1 << 18, (1 << 20,), generator=g)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(40):
            h = torch.relu(a @ w)
            h = torch.relu(h @ w)
        for _ in range(10):
            table[idx].sum()
            torch.exp(-torch.cumsum(torch.rand(1 << 20, generator=g), 0) * 1e-6).sum()
        best = min(best, time.perf_counter() - t0)
    return best


def case_config(case: dict) -> C.RunConfig:
    """The ``fast`` preset with the case's fixed step count, seed and downscale (no validation, no
    checkpoints)."""
    return C.replace(
        C.get_preset("fast"),
        train={
            "iters": case["steps"],
            "minutes": None,
            "max_minutes": None,  # the case's steps are its contract: never capped
            "seed": case["seed"],
            "val_every": 0,
            "ckpt_every": 0,
            "lr_decay_steps": case["steps"],
        },
        data={"downscale": case["downscale"]},
    )


def case_name(case: dict) -> str:
    """``default`` for a nerflab dataset, ``default-blender`` for the same scene in a foreign
    layout, ``default-multiscale`` for its multi-scale benchmark."""
    layout = case.get("layout", "nerflab")
    if case.get("multiscale"):
        return f"{case['scene']}-multiscale"
    return case["scene"] if layout == "nerflab" else f"{case['scene']}-{layout}"


def run_case(case: dict, out: Path) -> dict:
    """synth -> (pose, for nerflab datasets) -> train -> eval of one case; its figures."""
    root = out / case_name(case)
    layout = case.get("layout", "nerflab")
    t0 = time.perf_counter()
    synthesize(
        case["scene"],
        root / "data",
        RenderConfig(
            res=case["res"],
            views=case["views"],
            spp=case["spp"],
            seed=case["seed"],
            layout=layout,
            multiscale=case.get("multiscale", False),
        ),
        force=True,
    )
    synth_s = time.perf_counter() - t0
    rep, pose_s = {}, None
    # the foreign layouts are trained as a user would, on the cameras they come with; the
    # multi-scale benchmark measures the fields, on the true cameras
    if layout == "nerflab" and not case.get("multiscale"):
        t0 = time.perf_counter()
        rep = run_pose(root / "data", root / "pose", PoseConfig(seed=case["seed"]))
        pose_s = time.perf_counter() - t0
    shutil.rmtree(root / "run", ignore_errors=True)
    res = train(case_config(case), root / "data", root / "run")
    m = run_eval(root / "run", root / "eval")
    truth = (rep.get("truth") or {}).get("summary") or {}
    box = json.loads((root / "run" / "meta.json").read_text())["box"]
    s = m["summary"]
    return {
        "psnr": s.get("psnr_scales_mean", s["psnr"]),
        "ssim": s.get("ssim_scales_mean", s["ssim"]),
        "psnr_worst_scale": min(g["psnr"] for g in s["by_scale"]) if s.get("by_scale") else None,
        "flicker_ratio": s.get("flicker_ratio"),
        "pose_rot_deg": (truth.get("rotation_error_deg") or {}).get("mean"),
        "box_side": max(h - lo for lo, h in zip(box["lo"], box["hi"])),
        "chamfer_l1": m["summary"].get("chamfer_l1"),
        "fscore_1pct": m["summary"].get("fscore_1pct"),
        "synth_s": synth_s,
        "pose_s": pose_s,
        "train_s": res.seconds,
        "render_s": m["summary"]["render_s_median"],
    }


def add_time_ratios(r: dict, ref: float) -> None:
    """Each stage's time in ``r`` (``synth_s`` ...) also as a ratio to the reference workload's
    ``ref`` seconds (``synth_ratio`` ...; None where the stage did not run)."""
    for k in ("synth", "pose", "train", "render"):
        r[f"{k}_ratio"] = r[f"{k}_s"] / ref if r[f"{k}_s"] is not None else None


def run_suite(out: Path) -> dict:
    ref = reference_workload()
    cases = {}
    for case in SUITE:
        r = run_case(case, out)
        add_time_ratios(r, ref)
        cases[case_name(case)] = r
        pose = (
            f"pose {r['pose_rot_deg']:.3f} deg ({r['pose_s']:.1f} s)"
            if r["pose_s"] is not None
            else "no pose stage"
        )
        if r.get("chamfer_l1") is not None:
            pose += f" | Chamfer {r['chamfer_l1']:.4f} F@1% {r['fscore_1pct']:.3f}"
        print(
            f"  {case_name(case):15s} PSNR {r['psnr']:.2f} SSIM {r['ssim']:.3f} box "
            f"{r['box_side']:.2f} | {pose} | synth {r['synth_s']:.1f} s train {r['train_s']:.1f} s "
            f"render {r['render_s']:.2f} s",
            flush=True,
        )
    ref_after = reference_workload()
    return {"reference_s": ref, "reference_s_after": ref_after, "cases": cases}


# --- the suite as a batch of jobs (pipeline.orchestrate.jobs) -------------------------------------
#
# One job per case (``--case I``), each asking for every core of this machine by default, so that
# on one machine the cases still run one at a time and their times compare with the baselines'; a
# cluster runs one per node. The reference workload is timed here, before and after, as in
# run_suite. A benchmark measures afresh every time: its jobs are never skipped as up to date.


def case_result_path(out: Path, case: dict) -> Path:
    return out / case_name(case) / "case.json"


def case_jobs(out: Path, cpus: float | None = None) -> list[Job]:
    out = Path(out).absolute()
    cpus = cpus or float(os.cpu_count() or 1)
    return [
        Job(
            f"case/{case_name(c)}",
            (*B.PYTHON_M, "pipeline.commands", "bench", "--case", str(i), "--out", str(out)),
            cwd=str(out),
            num_cpus=cpus,
        )
        for i, c in enumerate(SUITE)
    ]


def run_case_job(i: int, out: Path) -> dict:
    """Case ``i`` of the suite in this process; its figures kept in ``case.json`` for the batch's
    driver."""
    r = run_case(SUITE[i], out)
    write_json_atomic(
        case_result_path(out, SUITE[i]), {**r, "host_reference_s": reference_workload()}
    )
    return r


def run_suite_batch(out: Path, cfg: BatchConfig, cpus: float | None = None, progress=None) -> dict:
    """:func:`run_suite` with its cases as a batch of jobs; a case whose job failed is missing from
    the result."""
    out.mkdir(parents=True, exist_ok=True)
    for case in SUITE:  # never read a figure of an earlier run
        case_result_path(out, case).unlink(missing_ok=True)
    ref = reference_workload()
    result = run_jobs(case_jobs(out, cpus), cfg, progress)
    B.report(result, "make bench")
    cases = {}
    for case in SUITE:
        path = case_result_path(out, case)
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        add_time_ratios(r, ref)
        cases[case_name(case)] = r
    return {"reference_s": ref, "reference_s_after": reference_workload(), "cases": cases}


def median_or_none(values: list) -> float | None:
    """The median of the values that exist (a foreign-layout case has no pose time), else None."""
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def tolerances(runs: list[dict]) -> dict:
    """Per case and metric: max(3 x run-to-run standard deviation, floor)."""
    tol = {}
    for scene in runs[0]["cases"]:
        tol[scene] = {}
        for k, (_, floor) in METRICS.items():
            vals = [r["cases"][scene][k] for r in runs if r["cases"][scene].get(k) is not None]
            if not vals:
                continue
            sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
            spread = sd / statistics.mean(vals) if k in RATIO_KEYS and vals else sd
            tol[scene][k] = max(3 * spread, floor)
    return tol


def reference_drift(run: dict) -> float | None:
    """Relative change of the reference workload's time from before to after the suite (None: not
    timed after)."""
    after = run.get("reference_s_after")
    return None if after is None else after / run["reference_s"] - 1.0


def drift_tolerance(reference_s: list[float] | float | None) -> float:
    """max(3 x the relative spread of the baseline runs' reference times,
    :data:`REFERENCE_DRIFT_FLOOR`)."""
    refs = reference_s if isinstance(reference_s, list) else [reference_s] if reference_s else []
    spread = statistics.stdev(refs) / statistics.mean(refs) if len(refs) > 1 else 0.0
    return max(3 * spread, REFERENCE_DRIFT_FLOOR)


def drift_lines(current: dict, baseline: dict) -> tuple[list[str], bool]:
    """The reference workload's row (before / after the suite) and, when it drifted, what that
    means."""
    drift = reference_drift(current)
    if drift is None:
        return [], False
    tol = drift_tolerance(baseline.get("reference_s"))
    drifted = abs(drift) > tol
    row = (
        f"{'machine':15s} {'reference_s':13s} {current['reference_s']:10.4f} "
        f"{current['reference_s_after']:10.4f} {drift:>+10.1%} {tol:>10.0%}  "
        f"{'DRIFT' if drifted else 'ok'}"
    )
    lines = [row]
    if drifted:
        lines.append(
            f"the machine's speed changed by {drift:+.0%} during the suite (reference workload "
            f"{current['reference_s']:.3f} s before, {current['reference_s_after']:.3f} s after): "
            "the time ratios above are not comparable with the baselines; rerun on a quiet machine"
        )
    return lines, drifted


def compare(current: dict, baseline: dict) -> tuple[list[str], bool]:
    """Table rows of every metric against the baselines, and whether anything regressed or
    drifted."""
    lines = [
        f"{'case':15s} {'metric':13s} {'baseline':>10s} {'now':>10s} {'delta':>10s} "
        f"{'tolerance':>10s}  verdict"
    ]
    failed = False
    for scene, base in baseline["cases"].items():
        now = current["cases"].get(scene)
        if now is None:
            lines.append(f"{scene:15s} missing from this run")
            failed = True
            continue
        for k, (direction, _) in METRICS.items():
            b, n = base.get(k), now.get(k)
            if b is None or n is None:
                continue
            tol = baseline["tolerance"][scene].get(k, METRICS[k][1])
            delta = n - b
            rel = delta / b if k in RATIO_KEYS else delta
            worse = -direction * rel > tol
            failed |= worse
            shown = f"{rel:+.1%}" if k in RATIO_KEYS else f"{delta:+.4f}"
            tol_s = f"{tol:.0%}" if k in RATIO_KEYS else f"{tol:.4f}"
            lines.append(
                f"{scene:15s} {k:13s} {b:10.4f} {n:10.4f} {shown:>10s} {tol_s:>10s}  "
                f"{'REGRESSION' if worse else 'ok'}"
            )
    for scene in current["cases"]:
        if (
            scene not in baseline["cases"]
        ):  # a case added to the suite since the baselines were written
            lines.append(
                f"{scene:15s} no baseline yet (make bench-update records one); not compared"
            )
    drift, drifted = drift_lines(current, baseline)
    return lines + drift, failed or drifted
