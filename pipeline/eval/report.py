"""The eval stage's ``index.html``: one static page (no scripts, no external resources) of a
``metrics.json`` record (see :mod:`pipeline.eval.evaluation`): the headline metrics, the figures of
every stage in the run's lineage, the protocol, the decisions the training run took from the data,
the per-view table, the ``views/`` images, the orbit and depth videos and the trade-off plot when
there are.

Every value from the record is HTML-escaped; an absent value shows as a dash (also ``null``, which
``metrics.json`` holds where a metric was NaN or infinite; see ``non_finite`` in the record).
"""

from __future__ import annotations

import html
import json

_STYLE = """<style>body{font-family:sans-serif;margin:2em;\
max-width:1200px}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child{text-align:left}
.stages td{text-align:left}figure{display:inline-block;margin:6px}img{image-rendering:pixelated;\
max-width:100%}.big{font-size:1.3em}</style>"""


def _fmt(v, nd=3) -> str:
    """A table cell: floats with ``nd`` decimals, None as a dash, anything else escaped."""
    if v is None:
        return "&mdash;"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return html.escape(str(v))


def view_rows(views: list[dict]) -> str:
    """One ``<tr>`` per test view: PSNR (raw, after an affine colour fit, fitted left / scored
    right), SSIM, CIELAB delta E, LPIPS, depth abs-rel and RMSE, mask IoU, render time."""
    return "".join(
        f"<tr><td>{html.escape(v['name'])}</td><td>{_fmt(v['psnr'], 2)}</td><td>"
        f"{_fmt(v.get('psnr_affine'), 2)}</td><td>{_fmt(v.get('psnr_lr'), 2)}</td><td>"
        f"{_fmt(v['ssim'])}</td><td>{_fmt(v.get('delta_e'), 2)}</td><td>{_fmt(v.get('lpips'))}</td>"
        f"<td>{_fmt(v.get('depth_abs_rel'), 4)}</td><td>{_fmt(v.get('depth_rmse'), 4)}</td><td>"
        f"{_fmt(v.get('mask_iou'))}</td><td>{_fmt(v['render_s'], 2)}</td></tr>"
        for v in views
    )


def view_figures(views: list[dict]) -> str:
    """One ``<figure>`` per test view: its ``views/NAME.png`` (prediction | truth | error x4)."""
    return "".join(
        f"<figure><img src='{html.escape(v['image'])}' alt='{html.escape(v['name'])}'><figcaption>"
        f"{html.escape(v['name'])}: {_fmt(v.get('psnr'), 2)} dB (prediction | truth | error "
        "x4)</figcaption></figure>"
        for v in views
    )


def _synth_row(sy: dict) -> str:
    t = sy.get("timings") or {}
    return (
        f"<tr><td>synth</td><td>scene {html.escape(str(sy.get('scene')))}, "
        f"{html.escape(str(sy.get('variant')))}, {html.escape(json.dumps(sy.get('config')))}</td>"
        f"<td>{_fmt(t.get('total_s'), 1)} s total, {_fmt(t.get('render_s_per_view_median'), 2)} "
        "s/view</td></tr>"
    )


def _pose_row(p: dict) -> str:
    tr = p.get("truth") or {}
    rot = tr.get("rotation_error_deg") or {}
    cen = tr.get("centre_error") or {}
    return (
        f"<tr><td>pose</td><td>{p.get('n_registered')}/{p.get('n_views')} registered, "
        f"{tr.get('n_correct', '?')} correct; rotation error mean {_fmt(rot.get('mean'))} / max "
        f"{_fmt(rot.get('max'))} deg; centre error mean {_fmt(cen.get('mean'), 4)} of the radius; "
        f"{html.escape(json.dumps((p.get('config') or {}).get('mapper')))} "
        f"mapper{pose_confidence_table(p)}</td><td>"
        f"{_fmt((p.get('timings') or {}).get('total_s'), 1)} s</td></tr>"
    )


def pose_confidence_table(p: dict) -> str:
    """The pose stage's truth-free check (``confidence`` of its pose_report.json): the decision and
    one row per registered view (verdict, epipolar agreement, verified pairs, points, track length,
    reprojection error, the other mapper's rotation difference). ``p`` is the lineage's pose entry;
    when it does not carry ``confidence``, the pose_report.json in its ``data_dir`` is read. Empty
    when the check did not run."""
    c = p.get("confidence")
    if c is None and p.get("data_dir"):
        try:
            with open(f"{p['data_dir']}/pose_report.json", encoding="utf-8") as f:
                c = json.load(f).get("confidence")
        except (OSError, ValueError):
            c = None
    if not c or not c.get("enabled"):
        return ""
    alt = next((m for m in ("global", "incremental") if m != c.get("kept_mapper")), "other")
    rows = "".join(
        f"<tr><td>{html.escape(str(v['name']))}</td><td>{html.escape(str(v['verdict']))}</td><td>"
        f"{_fmt(v.get('epipolar_agreement'))}</td><td>{_fmt(v.get('n_pairs'))}</td><td>"
        f"{_fmt(v.get('n_points3D'))}</td><td>{_fmt(v.get('mean_track_length'), 2)}</td><td>"
        f"{_fmt(v.get('mean_reprojection_error_px'))}</td><td>"
        f"{_fmt(v.get(f'{alt}_rotation_diff_deg'), 2)}</td><td>"
        f"{html.escape(str(v.get('reason') or ''))}</td></tr>"
        for v in c.get("views", [])
    )
    return (
        f"<p id='pose-confidence'>pose check: <b>{html.escape(str(c.get('verdict')))}</b>, "
        f"{_fmt(c.get('n_trusted'))} trusted, {_fmt(c.get('n_flagged'))} flagged "
        f"({html.escape(str(c.get('distrusted')))}); {html.escape(str(c.get('decision')))}</p>"
        "<table class='pose-confidence'><tr><th>view</th><th>verdict</th><th>epipolar "
        "agreement</th><th>pairs</th><th>points</th><th>track length</th><th>reprojection "
        f"px</th><th>{html.escape(alt)} rotation diff deg</th><th>reason</th></tr>{rows}</table>"
    )


def _train_row(tr: dict) -> str:
    return (
        f"<tr><td>train</td><td>preset {html.escape(str(tr.get('preset')))}, {tr.get('steps')} "
        f"steps, {_fmt(tr.get('n_params'))} parameters, {html.escape(str(tr.get('precision')))}"
        f"</td><td>{_fmt(tr.get('train_seconds'), 1)} s</td></tr>"
    )


def _eval_row(s: dict) -> str:
    return (
        f"<tr><td>eval</td><td>{s['n_views']} test views at {s['image_size'][0]}x"
        f"{s['image_size'][1]}</td><td>{_fmt(s['render_s_median'], 2)} s/view render</td></tr>"
    )


def stage_rows(stages: dict, summary: dict) -> str:
    """One ``<tr>`` per stage of the lineage (synth and pose where present, train, eval)."""
    rows = []
    if "synth" in stages:
        rows.append(_synth_row(stages["synth"]))
    if "pose" in stages:
        rows.append(_pose_row(stages["pose"]))
    rows.append(_train_row(stages.get("train", {})))
    rows.append(_eval_row(summary))
    return "".join(rows)


def protocol_items(protocol: dict) -> str:
    """One ``<li>`` per protocol entry (lists joined with commas)."""
    return "".join(
        f"<li><b>{html.escape(k)}</b>: "
        f"{html.escape(str(v) if not isinstance(v, list) else ', '.join(map(str, v)))}</li>"
        for k, v in protocol.items()
    )


def decision_items(decisions: list[dict] | None) -> str:
    """One ``<li>`` per decision the training run took from the data (name = value: reason)."""
    return "".join(
        f"<li><b>{html.escape(d['name'])}</b> = {html.escape(str(d['value']))}: "
        f"{html.escape(d['reason'])}</li>"
        for d in (decisions or [])
    )


def scales_table(s: dict) -> str:
    """The per-scale figures of a multi-scale test split (nothing for a single scale), and the
    dolly's flicker where it was measured."""
    out = ""
    if s.get("by_scale"):
        rows = "".join(
            f"<tr><td>1/{g['scale']:g}</td><td>{g['image_size'][0]}x{g['image_size'][1]}</td>"
            f"<td>{g['n_views']}</td><td>{_fmt(g['psnr'], 2)}</td><td>{_fmt(g['ssim'])}</td></tr>"
            for g in s["by_scale"]
        )
        out += (
            "<h2>By scale</h2><table id='scales'><tr><th>scale</th><th>size</th><th>views</th>"
            f"<th>PSNR</th><th>SSIM</th></tr>{rows}<tr><td>mean</td><td></td><td></td>"
            f"<td><b>{_fmt(s['psnr_scales_mean'], 2)}</b></td>"
            f"<td><b>{_fmt(s['ssim_scales_mean'])}</b></td></tr></table>"
        )
    if s.get("flicker_ratio") is not None:
        out += (
            f"<p id='flicker'>Dolly flicker (mean absolute frame-to-frame difference): "
            f"{_fmt(s['flicker'], 4)}, the truth's {_fmt(s['flicker_truth'], 4)} "
            f"(<b>{_fmt(s['flicker_ratio'], 2)}x</b>).</p>"
        )
    return out


def appearance_line(s: dict) -> str:
    """The appearance protocols beside the raw PSNR (``psnr_affine``, ``psnr_lr``; nothing for a
    record without them)."""
    if s.get("psnr_affine") is None and s.get("psnr_lr") is None:
        return ""
    return (
        "<p id='appearance'>Test PSNR after an affine colour fit of each render to its image (3x4, "
        f"least squares): <b>{_fmt(s.get('psnr_affine'), 2)} dB</b>; fitted on the left half, "
        f"scored on the right half: <b>{_fmt(s.get('psnr_lr'), 2)} dB</b> (raw: "
        f"{_fmt(s.get('psnr'), 2)} dB).</p>"
    )


def unscored_items(m: dict) -> str:
    """The list of what the eval could not score and why (nothing for a record without one)."""
    items = "".join(
        f"<li><b>{html.escape(u['what'])}</b>: {html.escape(str(u['why']))}</li>"
        for u in m.get("not_scored") or []
    )
    return f"<h2>Not scored</h2><ul id='not-scored'>{items}</ul>" if items else ""


def video_section(videos: dict | None) -> str:
    """The report's orbit and depth videos (``videos`` of metrics.json,
    :mod:`pipeline.eval.videos`): two looping ``<video>`` elements, or nothing when there are
    none."""
    if not videos or not videos.get("videos"):
        return ""
    files = videos["videos"]
    w, h = videos.get("size") or (None, None)
    caption = (
        f"{_fmt(videos.get('frames'))} frames of the {html.escape(str(videos.get('path')))} path "
        f"at {_fmt(w)}x{_fmt(h)}, {_fmt(videos.get('render_s_median'), 2)} s per frame"
    )
    return "<h2>Videos</h2>" + "".join(
        f"<figure><video id='video-{html.escape(k)}' src='{html.escape(f)}' "
        f"width='{4 * w if w else 256}' autoplay loop muted playsinline controls></video>"
        f"<figcaption>{html.escape(k)}: {caption}</figcaption></figure>"
        for k, f in files.items()
    )


def geometry_line(s: dict) -> str:
    """The summary's geometry sentence (nothing where geometry was not scored)."""
    if s.get("chamfer_l1") is None:
        return ""
    return (
        f" Geometry: Chamfer-L1 <b>{_fmt(s.get('chamfer_l1'), 4)}</b>, F-score@1% "
        f"<b>{_fmt(s.get('fscore_1pct'))}</b>, normal consistency "
        f"{_fmt(s.get('normal_consistency'))}."
    )


def geometry_section(m: dict) -> str:
    """The geometry scores against the true meshes (``m["geometry"]``,
    :mod:`pipeline.eval.geometry`), the pose stage's sparse points beside them and the error
    picture; nothing where geometry was not scored (the 'Not scored' list says why) or for a record
    without geometry."""
    g = m.get("geometry") or {}
    s = g.get("scores")
    if not s:
        return ""
    tau = g.get("thresholds") or {}
    rows = [
        (
            "accuracy (prediction to truth)",
            f"{_fmt(s.get('accuracy_mean'), 4)} mean, {_fmt(s.get('accuracy_p90'), 4)} p90",
        ),
        (
            "completeness (truth to prediction)",
            f"{_fmt(s.get('completeness_mean'), 4)} mean, {_fmt(s.get('completeness_p90'), 4)} p90",
        ),
        ("Chamfer-L1", _fmt(s.get("chamfer_l1"), 4)),
        (
            f"F-score at 1% of the diagonal ({_fmt(tau.get('1pct'), 4)})",
            f"{_fmt(s.get('fscore_1pct'))} (precision {_fmt(s.get('precision_1pct'))}, recall "
            f"{_fmt(s.get('recall_1pct'))})",
        ),
        (
            f"F-score at 0.5% ({_fmt(tau.get('05pct'), 4)})",
            f"{_fmt(s.get('fscore_05pct'))} (precision {_fmt(s.get('precision_05pct'))}, recall "
            f"{_fmt(s.get('recall_05pct'))})",
        ),
        ("normal consistency", _fmt(s.get("normal_consistency"))),
    ]
    sp = g.get("sparse_points")
    if sp:
        rows.append(
            (
                "pose stage's sparse points: accuracy",
                (
                    f"{_fmt(sp.get('accuracy_mean'), 4)} mean, {_fmt(sp.get('accuracy_p90'), 4)} "
                    f"p90 over {_fmt(sp.get('n_in_crop'))} of {_fmt(sp.get('n_points'))} points; "
                    f"{_fmt(sp.get('within_1pct'))} within 1%"
                ),
            )
        )
    ex = g.get("export") or {}
    table = "".join(f"<tr><td>{html.escape(k)}</td><td>{v}</td></tr>" for k, v in rows)
    pic = (
        f"<figure><img src='{html.escape(g['picture'])}' alt='geometry error'><figcaption>the "
        "run's surface coloured by its distance to the truth | the truth coloured by its distance "
        "to the surface (viridis, 0 to 2% of the diagonal, clipped; white: "
        "nothing)</figcaption></figure>"
        if g.get("picture")
        else ""
    )
    return (
        "<h2>Geometry</h2><p id='geometry'>Against the true meshes (truth units; diagonal "
        f"{_fmt(g.get('diagonal'), 3)}; {_fmt(g.get('truth_seen_fraction'))} of the true surface "
        f"seen by a training camera; {_fmt(g.get('prediction_hidden_fraction'))} of the exported "
        "surface hidden inside the objects, counted in the accuracy); surface at "
        f"{_fmt(ex.get('resolution'))} samples per side, level {_fmt(ex.get('level'), 1)}, "
        f"{_fmt(ex.get('n_faces'))} faces; {_fmt(g.get('seconds'), 1)} s.</p><table "
        f"class='stages'>{table}</table>{pic}"
    )


def report_html(m: dict, has_plot: bool) -> str:
    """The page of the ``metrics.json`` record ``m``; ``has_plot``: a ``tradeoff.png`` lies beside
    it."""
    s = m["summary"]
    decisions = decision_items(m["stages"].get("train", {}).get("decisions"))
    plot = (
        "<h2>Speed / accuracy trade-off</h2><img src='tradeoff.png' alt='trade-off plot'>"
        if has_plot
        else ""
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>nerflab report: \
{html.escape(str(m["preset"]))}</title>
{_STYLE}</head>
<body><h1>nerflab report</h1>
<p class="big" id="summary">Test PSNR <b>{_fmt(s.get("psnr"), 2)} dB</b>, SSIM <b>\
{_fmt(s.get("ssim"))}</b>, LPIPS {_fmt(s.get("lpips"))},
colour delta E {_fmt(s.get("delta_e"), 2)} (chroma bias {_fmt(s.get("chroma_bias"), 2)}),
depth abs-rel {_fmt(s.get("depth_abs_rel"), 4)}, mask IoU {_fmt(s.get("mask_iou"))} over \
{s["n_views"]} views;
trained {_fmt(m.get("train_seconds"), 1)} s ({m.get("steps")} steps), rendering \
{_fmt(s["render_s_median"], 2)} s per view.{geometry_line(s)}</p>
{appearance_line(s)}
{scales_table(s)}
{unscored_items(m)}
{geometry_section(m)}
<h2>Stages</h2><table class='stages'><tr><th>stage</th><th>what</th><th>time</th></tr>\
{stage_rows(m["stages"], s)}</table>
<h2>Protocol</h2><ul>{protocol_items(m["protocol"])}</ul>
{"<h2>Decisions from the data</h2><ul>" + decisions + "</ul>" if decisions else ""}
<h2>Per view</h2><table><tr><th>view</th><th>PSNR</th><th>PSNR affine</th><th>PSNR left/right</th>\
<th>SSIM</th><th>delta E</th><th>LPIPS</th><th>depth abs-rel</th>
<th>depth RMSE</th><th>mask IoU</th><th>render s</th></tr>{view_rows(m["views"])}</table>
<h2>Images</h2>{view_figures(m["views"])}
{video_section(m.get("videos"))}
{plot}
<p>run: {html.escape(m["run_dir"])}; machine: {html.escape(str(m["machine"].get("cpu")))}, \
{m["machine"].get("cpu_count")} cores</p>
</body></html>
"""
