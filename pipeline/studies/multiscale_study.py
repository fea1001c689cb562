"""The multi-scale benchmark (``nerflab multiscale``, ``make multiscale``): anti-aliasing by pixel
footprints, measured side by side with the fields as they were.

Each scene is rendered twice: once multi-scale (``nerflab synth --multiscale``: every view at full,
1/2, 1/4 and 1/8 resolution, cameras on a near and a far sphere, a dolly with its truth) and once
as usual (one scale, one distance). The same preset then trains, for the same time budget:

=================  ============  =====================================================
variant            data          footprint (``--footprint``)
=================  ============  =====================================================
``ms-off``         multi-scale   off: points, the fast field before anti-aliasing
``ms-auto``        multi-scale   auto: the rule decides (on: footprints span > 2x)
``single-off``     single-scale  off
``single-auto``    single-scale  auto (the rule decides: off)
``single-on``      single-scale  on, forced (what the feature costs where it is not needed)
=================  ============  =====================================================

(``--paper`` adds ``ms-pe`` and ``ms-ipe``: the paper-small preset with the positional encoding and
mip-NeRF's integrated one.) Each run is evaluated on every scale of its test views (PSNR, SSIM and
their means) and, on multi-scale data, on the dolly's flicker against the truth's. Entry point
:func:`run_study`; finished steps are skipped, so an interrupted study resumes; ``OUT`` gets
``results.json`` and ``table.md``.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.core.fsutil import (
    directory_lock,
    read_json_or,
    refuse_non_directory,
    write_json_atomic,
    write_text_atomic,
)
from pipeline.orchestrate.runner import synth_command
from pipeline.studies.artefact_study import StudyStepError, decision_value, run_steps, table_cell

SCENES = ("default", "glossy")
# (name, multi-scale data, preset (None: the study's), extra train arguments)
VARIANTS = (
    ("ms-off", True, None, ["--footprint", "off"]),
    ("ms-auto", True, None, []),
    ("single-off", False, None, ["--footprint", "off"]),
    ("single-auto", False, None, []),
    ("single-on", False, None, ["--footprint", "on"]),
)
PAPER_VARIANTS = (
    ("ms-pe", True, "paper-small", ["--encoding", "pe"]),
    ("ms-ipe", True, "paper-small", ["--encoding", "ipe"]),
)


def variant_names(paper: bool = True) -> list[str]:
    return [v[0] for v in VARIANTS + (PAPER_VARIANTS if paper else ())]


def plan(
    scene: str,
    variant: tuple,
    out: Path,
    minutes: float,
    preset: str,
) -> list[tuple[str, Path, list[str]]]:
    """The train and eval steps of one run (``nerflab`` arguments, with the file each leaves)."""
    name, multi, own_preset, extra = variant
    data = out / f"data-{scene}{'-ms' if multi else ''}"
    d = out / f"{scene}-{name}"
    train = ["train", str(data), "--out", str(d / "nerf"), "--preset", own_preset or preset]
    train += ["--minutes", str(minutes), "-q", *extra]
    if (d / "nerf" / "checkpoints").is_dir() and not (
        d / "nerf" / "checkpoints" / "final.pt"
    ).exists():
        train.append("--resume")
    return [
        ("train", d / "nerf" / "checkpoints" / "final.pt", train),
        (
            "eval",
            d / "eval" / "metrics.json",
            ["eval", str(d / "nerf"), "--out", str(d / "eval"), "--no-videos", "-q"],
        ),
    ]


def row(scene: str, name: str, run_dir: Path) -> dict:
    """One table row from the run's meta.json and its eval's metrics.json."""
    meta = read_json_or(run_dir / "nerf" / "meta.json", {})
    s = read_json_or(run_dir / "eval" / "metrics.json", {}).get("summary") or {}
    steps, secs = meta.get("steps"), meta.get("train_seconds")
    out = {
        "scene": scene,
        "variant": name,
        "preset": meta.get("preset"),
        "footprint": decision_value(meta, "footprint"),
        "steps": steps,
        "train_s": secs,
        "s_per_step": secs / steps if steps and secs else None,
        "psnr": s.get("psnr"),
        "ssim": s.get("ssim"),
        "psnr_mean": s.get("psnr_scales_mean", s.get("psnr")),
        "ssim_mean": s.get("ssim_scales_mean", s.get("ssim")),
        "flicker_ratio": s.get("flicker_ratio"),
    }
    for g in s.get("by_scale") or []:
        out[f"psnr_{g['scale']:g}"] = g["psnr"]
    return out


def run_study(
    out: str | Path,
    scenes: tuple[str, ...] = SCENES,
    res: int = 128,
    views: int = 40,
    spp: int = 64,
    minutes: float = 2.0,
    preset: str = "fast",
    paper: bool = False,
    log=print,
) -> list[dict]:
    """Render, train and evaluate every scene and variant into ``out`` (module docstring); the
    rows of ``results.json`` and ``table.md``."""
    out = refuse_non_directory(Path(out))
    out.mkdir(parents=True, exist_ok=True)
    settings = {"res": res, "views": views, "spp": spp, "minutes": minutes, "preset": preset}
    variants = VARIANTS + (PAPER_VARIANTS if paper else ())
    rows = []
    with directory_lock(out, "multi-scale study"):
        for scene in scenes:
            log(f"[{scene}]")
            for multi in (True, False):
                data = out / f"data-{scene}{'-ms' if multi else ''}"
                args = synth_command(scene, data, res, views, spp)
                run_steps(
                    [("synth", data / "meta.json", args + (["--multiscale"] if multi else []))], log
                )
            for v in variants:
                try:
                    run_steps(plan(scene, v, out, minutes, preset), log)
                    error = None
                except StudyStepError as e:
                    error = str(e)
                    log(f"  {scene}-{v[0]}: {e}")
                rows.append({**row(scene, v[0], out / f"{scene}-{v[0]}"), "error": error})
                write_json_atomic(out / "results.json", {**settings, "rows": rows})
        write_text_atomic(out / "table.md", table(rows, settings))
    return rows


COLUMNS = (
    "scene",
    "variant",
    "footprint",
    "steps",
    "s_per_step",
    "psnr_1",
    "psnr_2",
    "psnr_4",
    "psnr_8",
    "psnr_mean",
    "ssim_mean",
    "flicker_ratio",
)


def _side_by_side(rows: list[dict]) -> list[str]:
    """Per scene: the anti-aliased field against the points, and what the feature costs."""
    lines = []
    by = {(r["scene"], r["variant"]): r for r in rows}
    for scene in dict.fromkeys(r["scene"] for r in rows):
        off, on = by.get((scene, "ms-off"), {}), by.get((scene, "ms-auto"), {})
        s_off, s_on = by.get((scene, "single-off"), {}), by.get((scene, "single-on"), {})
        s_auto = by.get((scene, "single-auto"), {})
        if off.get("psnr_mean") is None or on.get("psnr_mean") is None:
            continue
        worst = min((on.get(f"psnr_{k}") or 0) - (off.get(f"psnr_{k}") or 0) for k in (1, 2, 4, 8))
        lines.append(
            f"- {scene}: mean PSNR over the 4 scales {table_cell(off['psnr_mean'])} -> "
            f"{table_cell(on['psnr_mean'])} dB ({on['psnr_mean'] - off['psnr_mean']:+.2f}), "
            f"worst scale {worst:+.2f} dB; flicker {table_cell(off.get('flicker_ratio'))}x -> "
            f"{table_cell(on.get('flicker_ratio'))}x the truth's"
        )
        if s_off.get("psnr") is not None and s_auto.get("psnr") is not None:
            lines.append(
                f"  single-scale: full-scale PSNR {table_cell(s_off['psnr'])} (off), "
                f"{table_cell(s_auto['psnr'])} (auto: footprint {s_auto.get('footprint')}), "
                f"{table_cell(s_on.get('psnr'))} (on)"
            )
        if s_off.get("s_per_step") and s_on.get("s_per_step"):
            lines.append(
                f"  step time on single-scale data, on / off: "
                f"{s_on['s_per_step'] / s_off['s_per_step']:.2f}x"
            )
    return lines


def table(rows: list[dict], settings: dict) -> str:
    head = (
        f"{settings['res']} px, {settings['views']} views, {settings['spp']} spp; "
        f"{settings['minutes']} min per run ({settings['preset']} unless said)"
    )
    lines = [head, "", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(table_cell(r.get(k)) for k in COLUMNS) + " |" for r in rows]
    lines += ["", *_side_by_side(rows)]
    failed = [f"- {r['scene']}-{r['variant']}: {r['error']}" for r in rows if r.get("error")]
    return "\n".join(lines + (["", "Failed steps:", *failed] if failed else [])) + "\n"
