"""``nerflab ablation``: the NeRF paper's ablation study (Table 2) on built-in synth scenes.

Rows (:data:`ROWS`, named as in the paper) switch the paper model's components through its config
fields; the same nine rows run on the fast hash-grid field where a switch has an analogue (the
table in :func:`_apply_row`).

Protocols (:data:`PROTOCOLS`): ``paper`` uses the paper's settings (8 x 256 MLP, 64 + 128 samples,
4096 rays, full-size images, 200k steps: a GPU's work); ``cpu`` scales image size, steps, batch
and MLP width the same way for every row (4 x 128 MLP, N_c/N_f halved, 64 x 64 images, a fixed
number of steps per row) to fit a 2-core machine (docs/results/ablation.md); ``--quick``: 32 x 32
images and fewer steps. The paper's 100 / 50 / 25 training images become all / half / a quarter
of the scene's training views. Noise: the complete model is trained with several seeds; a
difference smaller than twice their standard deviation is reported as a tie.

The rows run as a batch of jobs (:mod:`pipeline.orchestrate.jobs`: an embedded local Ray, or a
cluster, one row per CPU or GPU); ``--workers 1`` runs them one after the other in this process,
and ``--dry-run`` prints the jobs with their resources and estimated times.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from nerf import config as C
from nerf.trainer import train
from pipeline.benchmarks.regression import BASELINE, case_name
from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import (
    directory_lock,
    fingerprint,
    refuse_non_directory,
    write_json_atomic,
    write_text_atomic,
)
from pipeline.eval.score import evaluate_run
from pipeline.orchestrate import scene_batch as B
from pipeline.orchestrate.jobs import BatchConfig, BatchResult, Job, run_jobs
from pipeline.studies.result_cache import dataset_fingerprint, keep_result, kept_result
from synth.dataset import RenderConfig, synthesize
from synth.scene import get_scene

PAPER_TABLE = [  # (row, PSNR, SSIM, LPIPS) from Mildenhall et al. 2020, Table 2 (Blender scenes)
    ("No PE, VD, H", 26.67, 0.906, 0.136),
    ("No Pos. Encoding", 28.77, 0.924, 0.108),
    ("No View Dependence", 27.66, 0.925, 0.117),
    ("No Hierarchical", 30.06, 0.938, 0.109),
    ("Far Fewer Images", 27.78, 0.925, 0.107),
    ("Fewer Images", 29.79, 0.940, 0.096),
    ("Fewer Frequencies", 30.59, 0.944, 0.088),
    ("More Frequencies", 30.81, 0.946, 0.096),
    ("Complete Model", 31.01, 0.947, 0.081),
]
ROWS = [r[0] for r in PAPER_TABLE]


@dataclass(frozen=True)
class Protocol:
    """One study's budget, the same for every row (so rows differ only by their switch)."""

    res: int  # synth resolution (pixels per side)
    downscale: int  # training (and test) images are res / downscale pixels per side
    views: int  # views synth renders per scene (its own train / val / test split)
    steps: int  # training steps per row
    batch: int  # rays per step (the fast model takes at least 1024)
    seeds: int  # seeds of the complete model; their PSNR spread is the noise that makes ties
    test_views: int  # test views scored per scene and row
    scenes: tuple[str, ...]  # built-in scenes studied when none are named
    width: int  # paper model: units per trunk layer (its colour head gets half, at least 16)
    # paper model: trunk layers (the input skip goes to the middle one, layer 4 at depth 8)
    depth: int
    n_coarse: int  # paper model: N_c stratified samples per ray
    n_fine: int  # paper model: N_f hierarchical samples per ray


PROTOCOLS: dict[str, Protocol] = {
    "cpu": Protocol(
        res=256,
        downscale=4,
        views=40,
        steps=800,
        batch=1024,
        seeds=3,
        test_views=4,
        scenes=("default", "glossy"),
        width=128,
        depth=4,
        n_coarse=32,
        n_fine=64,
    ),
    "quick": Protocol(
        res=128,
        downscale=4,
        views=40,
        steps=150,
        batch=512,
        seeds=2,
        test_views=2,
        scenes=("default", "glossy"),
        width=64,
        depth=3,
        n_coarse=16,
        n_fine=32,
    ),
    "paper": Protocol(
        res=800,
        downscale=1,
        views=200,
        steps=200_000,
        batch=4096,
        seeds=2,
        test_views=25,
        scenes=("default", "glossy", "multi"),
        width=256,
        depth=8,
        n_coarse=64,
        n_fine=128,
    ),
}


class AblationError(NerflabError, ValueError):
    """A bad argument to the study (reported before any training)."""


def paper_row_config(row: str, p: Protocol, n_train: int) -> C.RunConfig:
    base = C.get_preset("paper")
    skips = (4,) if p.depth == 8 else (p.depth // 2,)
    cfg = C.replace(
        base,
        field={
            "width": p.width,
            "depth": p.depth,
            "skips": skips,
            "color_width": max(p.width // 2, 16),
        },
        sampling={"n_coarse": p.n_coarse, "n_fine": p.n_fine},
        data={"downscale": p.downscale},
        train={
            "iters": p.steps,
            "batch_rays": p.batch,
            "lr_decay_steps": max(p.steps, 1) * 2 if p.steps < 200_000 else 500_000,
            "val_every": 0,
            "ckpt_every": 0,
            "precision": "auto",
        },
    )
    return _apply_row(cfg, row, n_train)


def fast_row_config(row: str, p: Protocol, n_train: int) -> C.RunConfig:
    cfg = C.get_preset("fast")
    cfg = dataclasses.replace(cfg, adaptive=False)
    cfg = C.replace(
        cfg,
        data={"downscale": p.downscale},
        train={
            "iters": p.steps,
            "max_minutes": None,  # the protocol's steps, as every row has them: never capped
            "batch_rays": max(p.batch, 1024),
            "lr_decay_steps": p.steps,
            "val_every": 0,
            "ckpt_every": 0,
        },
    )
    return _apply_row(cfg, row, n_train)


def _apply_row(cfg: C.RunConfig, row: str, n_train: int) -> C.RunConfig:
    """``row``'s switches on ``cfg``, through the settings of its field's kind:

    ====================  =============================  ======================================
    row                   paper model                    fast field analogue
    ====================  =============================  ======================================
    No PE, VD, H          no PE, no VD, no hierarchical   raw xyz input, no VD, no occupancy grid
    No Pos. Encoding      positional_encoding = False     raw xyz into the density MLP
    No View Dependence    view_dependence = False         colour MLP without directions
    No Hierarchical       one network, N_c + N_f samples  no occupancy grid (march every cell)
    Far Fewer Images      1/4 of the training images      same
    Fewer Images          1/2 of the training images      same
    Fewer Frequencies     L = 5                           finest resolution 2^5 = 32
    More Frequencies      L = 15                          finest resolution 4096
    Complete Model        L = 10, N_c = 64, N_f = 128     the fast preset (finest 512)
    ====================  =============================  ======================================
    """
    fast = isinstance(cfg.field, C.HashGridFieldConfig)
    f, s, d = {}, {}, {}
    if row in ("No PE, VD, H", "No Pos. Encoding"):
        f["positional_encoding"] = False
    if row in ("No PE, VD, H", "No View Dependence"):
        f["view_dependence"] = False
    if row in ("No PE, VD, H", "No Hierarchical"):
        s["hierarchical"] = False
        if not fast:
            s["n_coarse"] = cfg.sampling.n_coarse + cfg.sampling.n_fine
    if row == "Far Fewer Images":
        d["n_train_images"] = max(1, n_train // 4)
    if row == "Fewer Images":
        d["n_train_images"] = max(1, n_train // 2)
    if row in ("Fewer Frequencies", "More Frequencies"):
        L = 5 if row == "Fewer Frequencies" else 15
        if fast:
            f["finest_resolution"] = 2**L if L < 12 else 4096
        else:
            f["pos_freqs"] = L
    return dataclasses.replace(
        C.replace(cfg, field=f, sampling=s, data=d), preset=f"ablation/{row}"
    )


def row_key(cfg: C.RunConfig, data_fp: str, n_test: int) -> str:
    """The fingerprint of a finished row: its resolved config, its dataset and its test count.

    Every protocol setting reaches a row through one of them (steps, batch, MLP size, samples and
    downscale through the config; resolution and views through the synth fingerprint; test views
    as ``n_test``), so a changed protocol retrains exactly the rows whose result it changes.
    """
    return fingerprint({"config": dataclasses.asdict(cfg), "data": data_fp, "n_test": n_test})


def row_dir(out: Path, model: str, scene: str, row: str, seed: int) -> Path:
    """Where one row of one model, scene and seed is trained and its result kept."""
    return out / "runs" / model / scene / row.replace(" ", "_").replace(",", "") / f"seed{seed}"


ROW_RESULT = "ablation_row.json"  # a finished row's result, kept beside its run


def dataset_dir(out: Path, scene: str, p: Protocol) -> Path:
    return out / "data" / f"{scene}_{p.res}"


def _row_key_of(cfg: C.RunConfig, data: Path, n_test: int, seed: int) -> tuple[C.RunConfig, str]:
    cfg = C.replace(cfg, train={"seed": seed})
    return cfg, row_key(cfg, dataset_fingerprint(data), n_test)


def cached_row(cfg: C.RunConfig, data: Path, run_dir: Path, n_test: int, seed: int) -> dict | None:
    """The kept result of a finished row whose fingerprint matches (None: it must be trained)."""
    if not (data / "meta.json").exists():
        return None
    _, key = _row_key_of(cfg, data, n_test, seed)
    return kept_result(run_dir / ROW_RESULT, key)


def _train_eval(cfg: C.RunConfig, data: Path, run_dir: Path, n_test: int, seed: int) -> dict:
    # A finished row is kept (with the fingerprint of its config, dataset and test count), so an
    # interrupted study resumes where it stopped instead of retraining every row; a re-rendered
    # dataset (new synth fingerprint) retrains it.
    prev = cached_row(cfg, data, run_dir, n_test, seed)
    if prev is not None:
        return prev
    cfg, key = _row_key_of(cfg, data, n_test, seed)
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    res = train(cfg, data, run_dir)
    ev = evaluate_run(run_dir, limit=n_test)
    s = ev["summary"]
    result = {
        "psnr": s["psnr"],
        "ssim": s["ssim"],
        "train_s": res.seconds,
        "render_s": s["render_s_median"],
        "steps": res.steps,
        "wall_s": time.perf_counter() - t0,
    }
    keep_result(run_dir / ROW_RESULT, key, result)
    return result


def run_study(
    out: Path, protocol: str, scenes: list[str] | None = None, models=("paper", "fast"), log=print
) -> dict:
    """Run (or continue) the study into ``out``; one writer at a time holds ``out``'s lock."""
    out = refuse_non_directory(out)
    with directory_lock(out, "ablation study"):
        return _run_study(out, protocol, scenes, models, log)


def check_study(protocol: str, scenes: list[str] | None, models) -> list[str]:
    """The scenes studied; every argument is checked before any training, not when the study
    reaches it."""
    if protocol not in PROTOCOLS:
        raise AblationError(f"unknown protocol {protocol!r}: choose from {', '.join(PROTOCOLS)}")
    bad = [m for m in models if m not in ("paper", "fast")]
    if bad:
        raise AblationError(f"unknown model(s) {', '.join(bad)}: choose paper and/or fast")
    scenes = list(scenes or PROTOCOLS[protocol].scenes)
    for scene in scenes:
        get_scene(scene)
    return scenes


def _run_study(out: Path, protocol: str, scenes: list[str] | None, models, log) -> dict:
    p = PROTOCOLS[protocol]
    scenes = check_study(protocol, scenes, models)
    results = {
        "protocol": protocol,
        "settings": dataclasses.asdict(p),
        "scenes": scenes,
        "rows": ROWS,
        "models": {},
        "noise": {},
    }
    out.mkdir(parents=True, exist_ok=True)
    datasets = {}
    for scene in scenes:
        ds = dataset_dir(out, scene, p)
        synthesize(scene, ds, RenderConfig(res=p.res, views=p.views, spp=32, seed=0))
        datasets[scene] = ds
    for model in models:
        make = paper_row_config if model == "paper" else fast_row_config
        per = {row: {} for row in ROWS}
        seeds_psnr = {}
        for scene, ds in datasets.items():
            n_train = len(json.loads((ds / "transforms.json").read_text())["train_filenames"])
            for row in ROWS:
                seeds = range(p.seeds) if row == "Complete Model" else range(1)
                rs = []
                for seed in seeds:
                    r = _train_eval(
                        make(row, p, n_train),
                        ds,
                        row_dir(out, model, scene, row, seed),
                        p.test_views,
                        seed,
                    )
                    rs.append(r)
                    log(
                        f"{model:5s} {scene:8s} {row:20s} seed {seed}: PSNR {r['psnr']:.2f} "
                        f"SSIM {r['ssim']:.3f} train {r['train_s']:.0f} s "
                        f"render {r['render_s']:.2f} s"
                    )
                per[row][scene] = {
                    "psnr": rs[0]["psnr"],
                    "ssim": rs[0]["ssim"],
                    "train_s": rs[0]["train_s"],
                    "render_s": rs[0]["render_s"],
                    "seeds": rs,
                }
                if row == "Complete Model":
                    seeds_psnr[scene] = [x["psnr"] for x in rs]
                results["models"][model] = per
                _save(out, results)
        noise = (
            statistics.mean(statistics.stdev(v) for v in seeds_psnr.values())
            if all(len(v) > 1 for v in seeds_psnr.values())
            else 0.0
        )
        results["noise"][model] = {"psnr_std_over_seeds": noise, "per_scene": seeds_psnr}
        for row in ROWS:
            vals = per[row]
            per[row]["mean"] = {
                k: statistics.mean(v[k] for sc, v in vals.items() if sc in datasets)
                for k in ("psnr", "ssim", "train_s", "render_s")
            }
        results["orderings"] = results.get("orderings", {})
        results["orderings"][model] = orderings(
            {row: per[row]["mean"]["psnr"] for row in ROWS}, noise
        )
        # Per scene too: view dependence can only pay on the glossy scene, and a mean hides that.
        results.setdefault("orderings_per_scene", {})[model] = {
            sc: orderings(
                {row: per[row][sc]["psnr"] for row in ROWS},
                statistics.stdev(seeds_psnr[sc]) if len(seeds_psnr[sc]) > 1 else 0.0,
            )
            for sc in datasets
        }
        _save(out, results)
    write_text_atomic(out / "table.md", markdown(results))
    _plot(results, out / "ablation.png")
    _save(out, results)
    return results


def _save(out: Path, results: dict) -> None:
    write_json_atomic(out / "results.json", results)


def _cmp(a: float, b: float, noise: float) -> str:
    tie = max(2 * noise, 0.1)
    return "tie" if abs(a - b) < tie else ("holds" if a > b else "does not hold")


def orderings(psnr: dict, noise: float) -> list[dict]:
    """The paper's orderings checked on our numbers (``holds`` / ``does not hold`` / ``tie``)."""
    full = psnr["Complete Model"]
    others = {r: v for r, v in psnr.items() if r != "Complete Model"}
    best_other = max(others, key=others.get)
    single = {r: psnr[r] for r in ("No Pos. Encoding", "No View Dependence", "No Hierarchical")}
    worst_single = min(single, key=single.get)
    out = [
        {
            "claim": "the complete model is best",
            "verdict": _cmp(full, others[best_other], noise),
            "detail": f"complete {full:.2f} vs best other ({best_other}) {others[best_other]:.2f}",
        },
        {
            "claim": "removing positional encoding costs most of the single removals",
            "verdict": "holds"
            if worst_single == "No Pos. Encoding"
            and _cmp(
                min(v for r, v in single.items() if r != worst_single), single[worst_single], noise
            )
            == "holds"
            else (
                "tie"
                if _cmp(single["No Pos. Encoding"], min(single.values()), noise) == "tie"
                else "does not hold"
            ),
            "detail": ", ".join(f"{r} {v:.2f}" for r, v in single.items()),
        },
        {
            "claim": "removing PE, VD and H together is worst",
            "verdict": _cmp(
                min(v for r, v in psnr.items() if r != "No PE, VD, H"), psnr["No PE, VD, H"], noise
            ),
            "detail": f"No PE, VD, H {psnr['No PE, VD, H']:.2f}",
        },
        {
            "claim": "fewer images cost more than fewer frequencies (25 images < L = 5)",
            "verdict": _cmp(psnr["Fewer Frequencies"], psnr["Far Fewer Images"], noise),
            "detail": (
                f"Far Fewer Images {psnr['Far Fewer Images']:.2f} vs Fewer Frequencies "
                f"{psnr['Fewer Frequencies']:.2f}"
            ),
        },
        {
            "claim": "50 images beat 25 images",
            "verdict": _cmp(psnr["Fewer Images"], psnr["Far Fewer Images"], noise),
            "detail": f"{psnr['Fewer Images']:.2f} vs {psnr['Far Fewer Images']:.2f}",
        },
        {
            "claim": "view dependence helps (glossy materials in the set)",
            "verdict": _cmp(full, psnr["No View Dependence"], noise),
            "detail": f"complete {full:.2f} vs no VD {psnr['No View Dependence']:.2f}",
        },
    ]
    return out


def markdown(results: dict) -> str:
    p = results["settings"]
    lines = [
        f"Protocol `{results['protocol']}`: scenes {', '.join(results['scenes'])}; "
        f"{p['res'] // p['downscale']}^2 images, "
        f"{p['steps']} steps of {p['batch']} rays per row, paper MLP {p['depth']}x{p['width']}, "
        f"N_c={p['n_coarse']}, N_f={p['n_fine']}; metrics sRGB over the white background, "
        f"{p['test_views']} test views per scene; LPIPS: absent (no weights shipped).",
        "",
    ]
    models = results["models"]
    head = "| row | published PSNR | published SSIM | published LPIPS |"
    sep = "|---|---|---|---|"
    for m in models:
        head += f" nerflab {m} PSNR | SSIM | train s | render s |"
        sep += "---|---|---|---|"
    lines += [head, sep]
    for i, (row, ps, ss, lp) in enumerate(PAPER_TABLE, 1):
        line = f"| {i}) {row} | {ps:.2f} | {ss:.3f} | {lp:.3f} |"
        for m, per in models.items():
            mean = per[row].get("mean")
            line += (
                f" {mean['psnr']:.2f} | {mean['ssim']:.3f} | {mean['train_s']:.0f} | "
                f"{mean['render_s']:.2f} |"
                if mean
                else " | | | |"
            )
        lines.append(line)
    for m, per in models.items():
        scenes = [sc for sc in results["scenes"] if all(sc in per[r] for r in ROWS)]
        if len(scenes) < 2:
            continue
        lines += [
            "",
            f"Per scene ({m}, PSNR / SSIM):",
            "",
            "| row | " + " | ".join(scenes) + " |",
            "|---|" + "---|" * len(scenes),
        ]
        for row in ROWS:
            lines.append(
                f"| {row} | "
                + " | ".join(
                    f"{per[row][sc]['psnr']:.2f} / {per[row][sc]['ssim']:.3f}" for sc in scenes
                )
                + " |"
            )
    for m, noise in results.get("noise", {}).items():
        lines.append(
            f"\nNoise ({m}): PSNR standard deviation over seeds of the complete model "
            f"{noise['psnr_std_over_seeds']:.3f} dB; differences below max(2 std, 0.1 dB) are ties."
        )
    for m, ords in results.get("orderings", {}).items():
        lines.append(f"\nOrderings of the paper on our protocol ({m}):")
        for o in ords:
            lines.append(f"- {o['claim']}: **{o['verdict']}** ({o['detail']})")
    for m, by_scene in results.get("orderings_per_scene", {}).items():
        scenes = list(by_scene)
        if len(scenes) < 2:
            continue
        lines += [
            "",
            f"The same orderings per scene ({m}; ties from that scene's seed noise):",
            "",
            "| claim | " + " | ".join(scenes) + " |",
            "|---|" + "---|" * len(scenes),
        ]
        for i, o in enumerate(by_scene[scenes[0]]):
            lines.append(
                f"| {o['claim']} | "
                + " | ".join(by_scene[sc][i]["verdict"] for sc in scenes)
                + " |"
            )
    return "\n".join(lines) + "\n"


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x = np.arange(len(ROWS))
    fig, ax = plt.subplots(figsize=(12, 4.5))
    ax.plot(x, [r[1] for r in PAPER_TABLE], "k*-", label="paper (Blender, GPU)")
    for m, per in results["models"].items():
        if all(per[r].get("mean") for r in ROWS):
            ax.plot(
                x,
                [per[r]["mean"]["psnr"] for r in ROWS],
                "o-",
                label=f"nerflab {m} ({results['protocol']})",
            )
    ax.set_xticks(x, ROWS, rotation=25, ha="right")
    ax.set_ylabel("test PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- the study as a batch of jobs (pipeline.orchestrate.jobs) ------------------------------------
#
# One job renders each scene's dataset; one job per (model, scene, row, seed) trains and scores that
# row (``--job``, below) after its scene's dataset. Rows are independent, so they run side by side
# on a machine's cores or a cluster's GPUs. Once every row is finished the study itself runs in this
# process, finds each row kept and only writes the table.

ROW_RATES = {
    # (model, device, large MLP) -> (seconds per step, rays per step of that figure, source). The
    # fast model's CPU rate is read from the regression benchmark's baselines instead (see
    # step_rate).
    ("paper", "cpu", False): (
        0.37,
        1024,
        "docs/results/tradeoff.md presets table, paper-small (4x128, 32 + 64 samples, bf16)",
    ),
    ("paper", "cpu", True): (
        4.3,
        1024,
        "docs/results/tradeoff.md presets table, paper (8x256, 64 + 128 samples, bf16)",
    ),
    ("paper", "gpu", True): (0.65, 4096, "the paper: 100k-300k steps in 1-2 days on one V100"),
    ("paper", "gpu", False): (
        0.65,
        4096,
        "the paper's V100 rate (an upper bound for a smaller MLP)",
    ),
    ("fast", "gpu", False): (
        0.65,
        4096,
        "no GPU figure of ours: the paper model's V100 rate, an upper bound",
    ),
}


def step_rate(model: str, device: str, p: Protocol, baseline: Path = BASELINE) -> tuple[float, str]:
    """Estimated seconds per training step of a row of ``model`` under ``p`` on ``device``, and its
    source."""
    rays = p.batch if model == "paper" else max(p.batch, 1024)
    if model == "fast" and device == "cpu":
        cases = json.loads(Path(baseline).read_text())["cases"]
        steps = json.loads(Path(baseline).read_text())["suite"][0]["steps"]
        per = statistics.mean(c["train_s"] for c in cases.values()) / steps
        ref_rays = C.get_preset("fast").train.batch_rays
        return (
            per * rays / ref_rays,
            f"{baseline.name}: the suite's mean fast-preset training time per step",
        )
    s, ref_rays, source = ROW_RATES[(model, device, model == "paper" and p.width > 128)]
    return s * rays / ref_rays, source


def synth_estimate(p: Protocol, baseline: Path = BASELINE) -> float:
    """Estimated seconds to render a protocol's dataset: the benchmark's synth time per view and
    pixel (32 spp)."""
    b = json.loads(Path(baseline).read_text())
    case = b["suite"][0]
    per_pixel_view = b["cases"][case_name(case)]["synth_s"] / (case["views"] * case["res"] ** 2)
    return per_pixel_view * p.views * p.res**2


def protocol_args(protocol: str) -> list[str]:
    return ["--quick"] if protocol == "quick" else ["--protocol", protocol]


def study_jobs(
    out: Path,
    protocol: str,
    scenes: list[str],
    models,
    cpus: float = 1.0,
    gpus: float | None = None,
) -> list[Job]:
    """The study's jobs: a dataset per scene, then every (model, scene, row, seed).

    Args:
        cpus: CPUs of each row (its thread count).
        gpus: GPUs of each row (None: 1 under the paper protocol, else 0).
    """
    out = Path(out).absolute()
    p = PROTOCOLS[protocol]
    gpus = (1.0 if protocol == "paper" else 0.0) if gpus is None else gpus
    device = "gpu" if gpus else "cpu"
    cli = (
        *B.PYTHON_M,
        "pipeline.commands",
        "ablation",
        "--out",
        str(out),
        *protocol_args(protocol),
        "--job",
    )
    synth_s = synth_estimate(p)
    jobs = [
        Job(
            f"data/{scene}", (*cli, "synth", scene), cwd=str(out), num_cpus=cpus, estimate_s=synth_s
        )
        for scene in scenes
    ]
    for model in models:
        rate, _ = step_rate(model, device, p)
        for scene in scenes:
            for row in ROWS:
                for seed in range(p.seeds if row == "Complete Model" else 1):
                    jobs.append(
                        Job(
                            f"{model}/{scene}/{row}/seed{seed}",
                            (*cli, "row", model, scene, row, str(seed)),
                            cwd=str(out),
                            deps=(f"data/{scene}",),
                            num_cpus=cpus,
                            num_gpus=gpus,
                            done=functools.partial(
                                row_done, out, protocol, model, scene, row, seed
                            ),
                            estimate_s=p.steps * rate,
                        )
                    )
    return jobs


def _row_config(protocol: str, model: str, ds: Path, row: str) -> C.RunConfig:
    p = PROTOCOLS[protocol]
    n_train = len(json.loads((ds / "transforms.json").read_text())["train_filenames"])
    return (paper_row_config if model == "paper" else fast_row_config)(row, p, n_train)


def row_done(out: Path, protocol: str, model: str, scene: str, row: str, seed: int) -> bool:
    """Whether a row is finished with the fingerprint it would have now (the study would keep
    it)."""
    p = PROTOCOLS[protocol]
    ds = dataset_dir(out, scene, p)
    if not (ds / "transforms.json").exists():
        return False
    return (
        cached_row(
            _row_config(protocol, model, ds, row),
            ds,
            row_dir(out, model, scene, row, seed),
            p.test_views,
            seed,
        )
        is not None
    )


def run_job(out: Path, protocol: str, kind: str, args: list[str]) -> dict:
    """One job of the study in this process: ``synth SCENE`` or ``row MODEL SCENE ROW SEED``."""
    p = PROTOCOLS[protocol]
    if kind == "synth":
        (scene,) = args
        synthesize(
            scene,
            dataset_dir(out, scene, p),
            RenderConfig(res=p.res, views=p.views, spp=32, seed=0),
        )
        return {"scene": scene}
    model, scene, row, seed = args
    ds = dataset_dir(out, scene, p)
    rd = row_dir(
        out, model, scene, row, int(seed)
    )  # the training takes the lock of its run directory itself
    return _train_eval(_row_config(protocol, model, ds, row), ds, rd, p.test_views, int(seed))


def run_study_batch(
    out: Path,
    protocol: str,
    scenes: list[str] | None,
    models,
    cfg: BatchConfig,
    cpus: float = 1.0,
    gpus: float | None = None,
    log=print,
    progress=None,
) -> tuple[BatchResult, dict | None]:
    """The study's rows as a batch of jobs, then the study in this process (every row kept by then).

    Returns the batch's result and the study's results (None when a job failed: the table waits
    for every row; running the study again resumes).
    """
    out = refuse_non_directory(out)
    scenes = check_study(protocol, scenes, models)
    with directory_lock(out, "ablation study"):
        jobs = study_jobs(out, protocol, scenes, models, cpus, gpus)
        result = run_jobs(jobs, cfg, progress)
        if result.failed:
            return result, None
        return result, _run_study(out, protocol, scenes, models, log)


def _say(s: str) -> None:
    print(s, flush=True)
