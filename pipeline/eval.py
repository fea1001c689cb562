"""The eval stage: score a trained run's novel views against held-out ground truth; write a report.

Output (``EVAL_DIR``)::

    metrics.json      per view and summary (PSNR, SSIM, LPIPS or its absence, depth abs-rel/RMSE,
                      mask IoU, render time), train time, model size, preset, machine, protocol,
                      and the figures of every earlier stage found in the run's lineage
    views/NAME.png    prediction | truth | error map (|difference| x 4, per pixel mean over RGB)
    index.html        one static page: protocol, stage figures, table, images, trade-off plot if any

When the run was trained on poses recovered by the pose stage, the true test cameras are mapped
into the reconstruction's frame with the pose stage's Sim(3) before rendering, the truth comes from
the synth dataset the poses were recovered from, and depths are converted back to true units.

LPIPS needs pretrained backbone weights that no package ships and nothing may download: it is
computed only when ``--lpips PATH`` names a TorchScript LPIPS model (``model(a, b)`` on ``[1, 3, h, w]``
tensors in ``[-1, 1]``), and reported as absent otherwise -- never approximated.
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path

import numpy as np

from nerf.trainer import RunDirError
from pipeline.core import imageio
from pipeline.core.errors import NerflabError

from .core.fsutil import atomic_directory, package_versions, write_json_atomic
from .core.machine import machine_info
from .core.sim3 import Sim3
from .evaluate import PROTOCOL, evaluate_run

EVAL_FORMAT = 1


class EvalError(NerflabError, ValueError):
    pass


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def lineage(run_dir: Path) -> dict:
    """Figures of the stages that produced a run: train meta, pose report, synth meta."""
    out: dict = {}
    meta = _read(run_dir / "meta.json") or {}
    out["train"] = {k: meta.get(k) for k in ("preset", "steps", "train_seconds", "n_params", "precision", "device",
                                             "image_size", "n_train_images", "val_psnr_linear", "decisions")}
    data_dir = Path(meta.get("data_dir", ""))
    dmeta = _read(data_dir / "meta.json") or {}
    if dmeta.get("stage") == "pose":
        rep = _read(data_dir / "pose_report.json") or {}
        out["pose"] = {"data_dir": str(data_dir), "config": rep.get("config"), "timings": rep.get("timings"),
                       "n_registered": rep.get("n_registered"), "n_views": rep.get("n_views"),
                       "n_points3D": rep.get("n_points3D"),
                       "mean_reprojection_error_px": rep.get("mean_reprojection_error_px"),
                       "truth": (rep.get("truth") or {}).get("summary")}
        synth_dir = Path(dmeta.get("input", ""))
        smeta = _read(synth_dir / "meta.json") or {}
    else:
        synth_dir, smeta = data_dir, dmeta
    if smeta.get("stage") == "synth":
        out["synth"] = {"data_dir": str(synth_dir), "scene": smeta.get("scene", {}).get("name"),
                        "config": smeta.get("config"), "variant": smeta.get("renderer", {}).get("variant"),
                        "timings": {k: v for k, v in smeta.get("timings", {}).items() if not isinstance(v, list)}}
    out["_pose_dataset"] = dmeta if dmeta.get("stage") == "pose" else None
    out["_synth_dir"] = str(synth_dir) if smeta.get("stage") == "synth" else None
    return out


def _lpips_model(path: str | None):
    if not path:
        return None, "absent: no LPIPS weights supplied (pass --lpips PATH to a TorchScript LPIPS model)"
    import torch

    p = Path(path)
    if not p.is_file():
        raise EvalError(f"{p}: LPIPS model not found")
    try:
        return torch.jit.load(str(p), map_location="cpu").eval(), f"computed with {p}"
    except Exception as e:
        raise EvalError(f"{p}: cannot load as a TorchScript LPIPS model: {e}") from e


def _lpips(model, a: np.ndarray, b: np.ndarray) -> float:
    import torch

    ta = torch.from_numpy(a.astype(np.float32)).permute(2, 0, 1)[None] * 2 - 1
    tb = torch.from_numpy(b.astype(np.float32)).permute(2, 0, 1)[None] * 2 - 1
    with torch.no_grad():
        return float(model(ta, tb).reshape(-1)[0])


def side_by_side(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``[h, 3w, 3]``: prediction | truth | error map (mean |difference| x 4, inferno-like ramp)."""
    err = np.clip(np.abs(pred - truth).mean(-1) * 4.0, 0.0, 1.0)
    ramp = np.stack([np.clip(1.5 * err, 0, 1), np.clip(1.5 * err - 0.5, 0, 1), np.clip(3 * err - 2, 0, 1) * 0.8 + 0.2 * err], -1)
    return np.concatenate([pred, truth, ramp], 1)


def run_eval(run_dir: str | Path, out_dir: str | Path, data_dir: str | Path | None = None, lpips: str | None = None,
             limit: int | None = None, tradeoff_png: str | Path | None = None) -> dict:
    """Evaluate ``run_dir`` on its test views and write ``out_dir`` atomically (see module docstring)."""

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    meta = _read(run_dir / "meta.json")
    if meta is None or not (run_dir / "config.json").is_file():
        raise EvalError(f"{run_dir}: not a nerflab run directory (no meta.json/config.json)")
    if not meta.get("complete"):
        raise EvalError(f"{run_dir}: the training run is incomplete (killed or still running); "
                        "resume it with `nerflab train ... --resume` before evaluating")
    lpips_model, lpips_note = _lpips_model(lpips)
    lin = lineage(run_dir)
    pose_ds = lin.pop("_pose_dataset")
    synth_dir = lin.pop("_synth_dir")
    sim = None
    truth_dir = Path(data_dir) if data_dir else None
    if pose_ds is not None and pose_ds.get("sim3_recon_from_true"):
        # Trained on recovered poses: render the *true* test cameras mapped into the reconstruction.
        sim = Sim3.from_dict(pose_ds["sim3_recon_from_true"])
        truth_dir = truth_dir or (Path(synth_dir) if synth_dir else None)
    t0 = time.perf_counter()
    try:
        ev = evaluate_run(run_dir, data_dir=truth_dir, limit=limit, keep_images=True, pose_map=sim)
    except RunDirError as e:
        raise EvalError(str(e)) from e
    eval_s = time.perf_counter() - t0

    with atomic_directory(out_dir) as tmp:
        (tmp / "views").mkdir()
        for row, im in zip(ev["views"], ev["images"]):
            if lpips_model is not None:
                row["lpips"] = _lpips(lpips_model, im["pred"], im["truth"])
            stem = Path(row["name"]).stem
            imageio.write_png(tmp / "views" / f"{stem}.png", side_by_side(im["pred"], im["truth"]))
            row["image"] = f"views/{stem}.png"
        s = ev["summary"]
        s["lpips"] = float(np.mean([r["lpips"] for r in ev["views"]])) if lpips_model is not None else None
        cfg = ev["config"]
        metrics = {
            "stage": "eval", "eval_format": EVAL_FORMAT, "run_dir": str(run_dir.resolve()),
            "truth_dir": str(truth_dir.resolve()) if truth_dir else meta.get("data_dir"),
            "preset": cfg.preset, "summary": s, "views": ev["views"],
            "protocol": {**PROTOCOL, "image_size": s["image_size"], "frames": ev["frames"], "split": ev["split"],
                         "lpips": lpips_note,
                         "cameras": "true test cameras mapped into the reconstruction frame by the pose stage's Sim(3)"
                         if sim is not None else "the dataset's test cameras"},
            "train_seconds": meta.get("train_seconds"), "steps": meta.get("steps"),
            "model_size": {"n_params": meta.get("n_params"),
                           "checkpoint_mb": (run_dir / "checkpoints" / "final.pt").stat().st_size / 2**20
                           if (run_dir / "checkpoints" / "final.pt").exists() else None},
            "peak_memory_mb": _peak_rss_mb(), "eval_seconds": eval_s,
            "machine": machine_info(), "versions": package_versions(), "stages": lin,
        }
        write_json_atomic(tmp / "metrics.json", metrics)
        if tradeoff_png and Path(tradeoff_png).is_file():
            import shutil

            shutil.copy(tradeoff_png, tmp / "tradeoff.png")
        (tmp / "index.html").write_text(report_html(metrics, (tmp / "tradeoff.png").exists()))
    return metrics


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _fmt(v, nd=3) -> str:
    if v is None:
        return "&mdash;"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return html.escape(str(v))


def report_html(m: dict, has_plot: bool) -> str:
    """A single static page (no scripts, no external resources)."""
    s = m["summary"]
    st = m["stages"]
    rows = "".join(
        f"<tr><td>{html.escape(v['name'])}</td><td>{_fmt(v['psnr'], 2)}</td><td>{_fmt(v['ssim'])}</td>"
        f"<td>{_fmt(v.get('lpips'))}</td><td>{_fmt(v.get('depth_abs_rel'), 4)}</td><td>{_fmt(v.get('depth_rmse'), 4)}</td>"
        f"<td>{_fmt(v.get('mask_iou'))}</td><td>{_fmt(v['render_s'], 2)}</td></tr>" for v in m["views"])
    imgs = "".join(f"<figure><img src='{html.escape(v['image'])}' alt='{html.escape(v['name'])}'>"
                   f"<figcaption>{html.escape(v['name'])}: {v['psnr']:.2f} dB (prediction | truth | error x4)</figcaption></figure>"
                   for v in m["views"])
    stage_rows = []
    if "synth" in st:
        sy = st["synth"]
        t = sy.get("timings") or {}
        stage_rows.append(f"<tr><td>synth</td><td>scene {html.escape(str(sy.get('scene')))}, {html.escape(str(sy.get('variant')))}, "
                          f"{html.escape(json.dumps(sy.get('config')))}</td><td>{_fmt(t.get('total_s'), 1)} s total, "
                          f"{_fmt(t.get('render_s_per_view_median'), 2)} s/view</td></tr>")
    if "pose" in st:
        p = st["pose"]
        tr = p.get("truth") or {}
        rot = (tr.get("rotation_error_deg") or {})
        cen = (tr.get("centre_error") or {})
        stage_rows.append(f"<tr><td>pose</td><td>{p.get('n_registered')}/{p.get('n_views')} registered, "
                          f"{tr.get('n_correct', '?')} correct; rotation error mean {_fmt(rot.get('mean'))} / max "
                          f"{_fmt(rot.get('max'))} deg; centre error mean {_fmt(cen.get('mean'), 4)} of the radius; "
                          f"{html.escape(json.dumps((p.get('config') or {}).get('mapper')))} mapper</td>"
                          f"<td>{_fmt((p.get('timings') or {}).get('total_s'), 1)} s</td></tr>")
    tr = st.get("train", {})
    stage_rows.append(f"<tr><td>train</td><td>preset {html.escape(str(tr.get('preset')))}, {tr.get('steps')} steps, "
                      f"{_fmt(tr.get('n_params'))} parameters, {html.escape(str(tr.get('precision')))}</td>"
                      f"<td>{_fmt(tr.get('train_seconds'), 1)} s</td></tr>")
    stage_rows.append(f"<tr><td>eval</td><td>{s['n_views']} test views at {s['image_size'][0]}x{s['image_size'][1]}</td>"
                      f"<td>{_fmt(s['render_s_median'], 2)} s/view render</td></tr>")
    proto = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(str(v) if not isinstance(v, list) else ', '.join(map(str, v)))}</li>"
                    for k, v in m["protocol"].items())
    decisions = "".join(f"<li><b>{html.escape(d['name'])}</b> = {html.escape(str(d['value']))}: {html.escape(d['reason'])}</li>"
                        for d in (tr.get("decisions") or []))
    plot = "<h2>Speed / accuracy trade-off</h2><img src='tradeoff.png' alt='trade-off plot'>" if has_plot else ""
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>nerflab report: {html.escape(str(m['preset']))}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}td:first-child{{text-align:left}}
.stages td{{text-align:left}}figure{{display:inline-block;margin:6px}}img{{image-rendering:pixelated;max-width:100%}}.big{{font-size:1.3em}}</style></head>
<body><h1>nerflab report</h1>
<p class="big" id="summary">Test PSNR <b>{s['psnr']:.2f} dB</b>, SSIM <b>{s['ssim']:.3f}</b>, LPIPS {_fmt(s.get('lpips'))},
depth abs-rel {_fmt(s.get('depth_abs_rel'), 4)}, mask IoU {_fmt(s.get('mask_iou'))} over {s['n_views']} views;
trained {_fmt(m.get('train_seconds'), 1)} s ({m.get('steps')} steps), rendering {_fmt(s['render_s_median'], 2)} s per view.</p>
<h2>Stages</h2><table class='stages'><tr><th>stage</th><th>what</th><th>time</th></tr>{''.join(stage_rows)}</table>
<h2>Protocol</h2><ul>{proto}</ul>
{'<h2>Decisions from the data</h2><ul>' + decisions + '</ul>' if decisions else ''}
<h2>Per view</h2><table><tr><th>view</th><th>PSNR</th><th>SSIM</th><th>LPIPS</th><th>depth abs-rel</th>
<th>depth RMSE</th><th>mask IoU</th><th>render s</th></tr>{rows}</table>
<h2>Images</h2>{imgs}
{plot}
<p>run: {html.escape(m['run_dir'])}; machine: {html.escape(str(m['machine'].get('cpu')))}, {m['machine'].get('cpu_count')} cores</p>
</body></html>
"""
