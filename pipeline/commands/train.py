"""``nerflab train``: flags -> :class:`nerf.config.RunConfig`, then :func:`nerf.trainer.train`
(and the live viewer with ``--view``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nerf import config as C
from nerf.data.frame_paths import OutsideRootError
from nerf.engine import rundir
from nerf.engine.rundir import RunExistsError, load_run, read_meta
from nerf.trainer import train
from nerf.types import SceneBox
from pipeline.commands.args import non_negative_int, positive_float, positive_int
from pipeline.commands.view import serve_forever
from pipeline.core.errors import EXIT_USER_ERROR, ConfigError, NerflabError
from pipeline.viewer.server import FieldViewer, TrainingFeed, ViewerConfig, scene_from_dataset

# the text of ``nerflab train --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Train a radiance field (NeRF) on a dataset directory.

Reads a nerflab synth dataset, the pose stage's output, or a Blender
(NeRF-synthetic) or nerfstudio dataset, and writes the run directory --out: its
config, checkpoints and metrics. The preset sets the model and the budget (fast
by default: minutes on a CPU; paper, the paper's model, takes days there); the
flags below override single settings. --resume continues a run from its last
checkpoint; --view shows training live in a web viewer on localhost and keeps it
up with the final weights afterwards.

Examples:
  nerflab train data/default --out runs/default --preset fast
  nerflab train data/default --out runs/default --preset fast --resume
  nerflab train data/default --out runs/paper --preset paper --minutes 30 --view
"""

log = logging.getLogger("nerflab.train")
DEFAULT_PRESET = "fast"  # minutes on a CPU; paper is the GPU-days original
DOWNSCALES = (1, 2, 4, 8, 16)  # the factors nerf.config.DataConfig documents (0: auto)


def _downscale(text: str) -> int:
    if text == "auto":
        return 0
    if text.isdigit() and int(text) in DOWNSCALES:
        return int(text)
    raise argparse.ArgumentTypeError(f"choose auto or one of {DOWNSCALES}, not {text!r}")


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "data_dir",
        help="dataset directory (nerflab synth, Blender NeRF-synthetic or nerfstudio layout)",
    )
    p.add_argument("--out", required=True, help="run directory (config, checkpoints, metrics)")
    p.add_argument(
        "--preset",
        choices=sorted(C.PRESETS),
        help=f"model preset: the model and the budget (default: {DEFAULT_PRESET}; paper: the "
        "paper's model, days on a CPU)",
    )  # None when not given: --resume refuses only a preset that was asked for
    p.add_argument(
        "--iters", type=positive_int, help="optimisation steps, 1 or more (default: the preset's)"
    )
    p.add_argument(
        "--minutes",
        type=positive_float,
        help="stop after this many minutes of training (more than 0)",
    )
    p.add_argument(
        "--max-minutes",
        type=positive_float,
        help="cap a run given neither --iters nor --minutes: when its setup (loading, the "
        "view-dependence probe) and its first 40 steps show that the preset's steps would take "
        "longer, it trains this many minutes less the setup instead, its learning rate decaying "
        "over them (default: the preset's cap, 8 min for fast, 12 for balanced)",
    )
    p.add_argument(
        "--downscale",
        type=_downscale,
        metavar="{auto,1,2,4,8,16}",
        help="read the images downscaled by this factor (default auto: the smallest that brings "
        "their longer side to at most 1024 px; 1 for smaller images)",
    )
    p.add_argument(
        "--seed",
        type=int,
        help="seed of initialisation, ray batches and jitter (default: the preset's)",
    )
    p.add_argument(
        "--batch-rays", type=positive_int, help="rays per step, 1 or more (default: the preset's)"
    )
    p.add_argument(
        "--precision", choices=["auto", "fp32", "bf16"], help="autocast precision (default auto)"
    )
    p.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    p.add_argument(
        "--threads",
        type=positive_int,
        help="torch CPU threads, 1 or more (default: torch's own choice)",
    )
    p.add_argument(
        "--allow-large",
        action="store_true",
        help="train even when one step is estimated to need more memory than is available "
        "(refused by default, before anything is written)",
    )
    p.add_argument(
        "--allow-outside-root",
        action="store_true",
        help="read images, masks and depths that the dataset names outside its own directory "
        "(absolute or ../ paths; refused by default, naming the frame)",
    )
    p.add_argument(
        "--val-every",
        type=non_negative_int,
        help="steps between validation renders (0: never; default: the preset's)",
    )
    p.add_argument(
        "--ckpt-every",
        type=non_negative_int,
        help="steps between checkpoints (default: the preset's)",
    )
    p.add_argument(
        "--table-budget-mb",
        type=positive_float,
        help="training memory the hash table may grow to when the images hold more detail than "
        "the preset's table (weights, gradients and Adam state; hash-grid presets; default: the "
        "preset's, 256 for fast, 512 for balanced)",
    )
    p.add_argument(
        "--contraction",
        choices=["auto", "on", "off"],
        help="contract the space outside the box and march rays to infinity (hash-grid presets; "
        "auto: on for opaque images without silhouettes, whose background is real)",
    )
    p.add_argument(
        "--distortion-loss",
        choices=["auto", "on", "off"],
        help="mip-NeRF 360's distortion loss, which gathers each ray's weight into one surface "
        "(hash-grid presets; auto: on, unless the silhouettes are mostly partly transparent: "
        "smoke, hair, glass)",
    )
    p.add_argument(
        "--sparse-depth",
        choices=["auto", "on", "off"],
        help="train the rays through the SfM points each view saw to end at those points "
        "(hash-grid presets; auto: on where the dataset keeps its COLMAP model and it matches "
        "the dataset's cameras, as nerflab pose writes it)",
    )
    p.add_argument(
        "--appearance",
        choices=["auto", "on", "off"],
        help="learn a per-training-image colour transform (exposure, white balance); novel views "
        "render with identity (auto: decided from the data)",
    )
    p.add_argument(
        "--footprint",
        choices=["auto", "on", "off"],
        help="anti-alias the hash grid by each ray's pixel footprint, fading the levels finer "
        "than it (hash-grid presets; auto: on when the training views' footprints span more "
        "than 2x: several distances or resolutions, a multi-scale dataset)",
    )
    p.add_argument(
        "--encoding",
        choices=["pe", "ipe"],
        help="how the paper's field encodes positions: pe, the paper's positional encoding of "
        "each sample point; ipe, mip-NeRF's integrated positional encoding of each sample's cone "
        "frustum through its pixel, which fades the frequencies finer than the pixel's footprint "
        "(anti-aliasing across distances and resolutions; paper presets only, refused on "
        "hash-grid presets; default: the preset's, pe)",
    )
    abl = p.add_argument_group("ablation switches (paper Table 2)")
    abl.add_argument("--no-pe", action="store_true", help="no positional encoding")
    abl.add_argument(
        "--no-view-dependence", action="store_true", help="colour does not depend on direction"
    )
    abl.add_argument("--no-hierarchical", action="store_true", help="one network, n-coarse samples")
    abl.add_argument("--pos-freqs", type=int, help="L for positions (paper: 10)")
    abl.add_argument("--n-coarse", type=int, help="N_c (paper: 64)")
    abl.add_argument("--n-fine", type=int, help="N_f (paper: 128)")
    abl.add_argument(
        "--n-train-images", type=int, help="use only the first K training images (default: all)"
    )


def _given(**settings) -> dict:
    """The settings whose flag was given (not None), in their order."""
    return {k: v for k, v in settings.items() if v is not None}


def refuse_another_preset(out: str, trained: str, asked: str | None) -> None:
    """A :class:`~pipeline.core.errors.ConfigError` when ``--resume`` is asked for preset
    ``asked`` on a run trained with preset ``trained``: the run's config.json wins, so ``asked``
    would be silently ignored."""
    if asked is None or asked == trained:
        return
    same = f" (or with --preset {trained})" if trained in C.PRESETS else ""
    raise ConfigError(
        f"{out}: the run was trained with preset {trained!r}, not {asked!r}; --resume continues "
        f"the run's own config.json, so --preset {asked} would be ignored: resume without "
        f"--preset{same}, or train preset {asked} into another --out"
    )


def refuse_encoding_of_another_field(cfg: C.RunConfig) -> None:
    """A :class:`~pipeline.core.errors.ConfigError` when ``--encoding`` is given for a field that
    has no such setting (the hash grid is its own encoding)."""
    if hasattr(cfg.field, "encoding"):
        return
    paper = sorted(n for n, p in C.PRESETS.items() if hasattr(p.field, "encoding"))
    raise ConfigError(
        f"--encoding chooses the encoding of the paper's MLP field; preset {cfg.preset!r} trains "
        f"the {cfg.field.kind!r} field, whose hash grid is its encoding: drop --encoding, or "
        f"train one of the presets {paper}"
    )


def config_from_args(a: argparse.Namespace) -> C.RunConfig:
    """The preset with the flags applied; with ``--resume``, the run's own config.json instead
    (a ``--preset`` other than the run's is refused: :func:`refuse_another_preset`).

    A flag for a setting the field's kind does not have (``--pos-freqs`` on a hash-grid preset) is a
    :class:`~pipeline.core.errors.ConfigError`.
    """
    if a.resume and rundir.has_config(a.out):
        cfg = rundir.read_config(a.out)
        refuse_another_preset(a.out, cfg.preset, a.preset)
    else:
        cfg = C.get_preset(a.preset or DEFAULT_PRESET)
    tr = _given(
        iters=a.iters,
        minutes=a.minutes,
        seed=a.seed,
        batch_rays=a.batch_rays,
        precision=a.precision,
        threads=a.threads,
        val_every=a.val_every,
        ckpt_every=a.ckpt_every,
    )
    if a.max_minutes is not None:
        tr["max_minutes"] = a.max_minutes
    elif a.iters is not None or a.minutes is not None:
        tr["max_minutes"] = None  # steps or minutes asked for are the run's, not capped
    if a.allow_large:
        tr["allow_large_memory"] = True
    if getattr(a, "sparse_depth", None) is not None:
        tr["sparse_depth"] = a.sparse_depth
    fi = {}
    if a.no_pe:
        fi["positional_encoding"] = False
    if a.no_view_dependence:
        fi["view_dependence"] = False
    if a.pos_freqs is not None:
        fi["pos_freqs"] = a.pos_freqs
    if getattr(a, "encoding", None) is not None:
        refuse_encoding_of_another_field(cfg)
        fi["encoding"] = a.encoding
    if getattr(a, "table_budget_mb", None) is not None:
        fi["table_budget_mb"] = a.table_budget_mb
    if getattr(a, "footprint", None) is not None:
        fi["footprint"] = a.footprint
    sa = _given(
        n_coarse=a.n_coarse,
        n_fine=a.n_fine,
        contraction=getattr(a, "contraction", None),
        distortion=getattr(a, "distortion_loss", None),
    )
    if a.no_hierarchical:
        sa["hierarchical"] = False
    da = _given(
        downscale=a.downscale,
        n_train_images=a.n_train_images,
        appearance=getattr(a, "appearance", None),
    )
    if getattr(a, "allow_outside_root", False):
        da["allow_outside_root"] = True
    return C.replace(cfg, train=tr, field=fi, sampling=sa, data=da)


def train_once(a: argparse.Namespace, on_step=None) -> int:
    """``nerflab train``; ``on_step(step, model)``: called after every step
    (:func:`nerf.trainer.train`)."""
    from tqdm import tqdm

    cfg = config_from_args(a)  # a NerflabError is printed by pipeline.commands.main
    bar = None  # drawn at the first step: a dataset refused before training draws none

    def progress(step, total, res, elapsed):
        nonlocal bar
        if bar is None and not a.quiet:
            bar = tqdm(total=cfg.train.iters, desc=f"train {cfg.preset}", unit="step")
        if bar is not None:
            bar.n = step
            rps = step * cfg.train.batch_rays / max(elapsed, 1e-9)
            bar.set_postfix(
                loss=f"{res.loss:.4f}", psnr=f"{res.psnr:.2f}", rays_s=f"{rps:.0f}", refresh=False
            )
            bar.refresh()

    try:
        r = train(cfg, a.data_dir, a.out, resume=a.resume, progress=progress, on_step=on_step)
    except NerflabError as e:
        if bar is not None:
            bar.close()
        print(f"nerflab train: error: {e}", file=sys.stderr)
        if isinstance(e, OutsideRootError):
            print("nerflab train: --allow-outside-root reads them anyway", file=sys.stderr)
        if isinstance(e, RunExistsError):
            print(
                "nerflab train: --resume continues it; --out chooses another directory",
                file=sys.stderr,
            )
        return EXIT_USER_ERROR
    except BaseException:  # Ctrl-C, SIGTERM, a bug: the bar's line ends before their message
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    val = f", val PSNR {r.val_psnr:.2f} dB (linear)" if r.val_psnr is not None else ""
    print(
        f"{r.run_dir}: {r.steps} steps in {r.seconds:.1f} s; train PSNR {r.final_psnr:.2f} dB{val}"
    )
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``nerflab train``'s flags and ``--view``."""
    _train_arguments(p)
    g = p.add_argument_group("live viewer")
    g.add_argument(
        "--view",
        action="store_true",
        help="show training live in a web viewer on localhost (the weights every 2 s); after "
        "training the viewer stays up with the final weights until Ctrl-C",
    )
    g.add_argument(
        "--port", type=int, default=ViewerConfig.port, help="the viewer's port (default 8080)"
    )


def run(a: argparse.Namespace) -> int:
    """``nerflab train``: :func:`train_once`, with ``--view`` fed to a viewer."""
    if not a.view:
        return train_once(a)
    # a NerflabError before training is printed by pipeline.commands.main
    cfg = config_from_args(a)
    box = None
    # the box the run trains in (a refit may have changed it); a new run's comes from the data
    if a.resume:
        b = read_meta(Path(a.out)).get("box")
        box = SceneBox(tuple(b["lo"]), tuple(b["hi"])) if b else None
    scene = scene_from_dataset(a.data_dir, cfg.data, box)
    v = FieldViewer(
        scene,
        None,
        cfg.train.chunk_rays,
        None,
        ViewerConfig(port=a.port),
        title=f"nerflab train: {Path(a.out).name}",
    )
    print(f"viewer at {v.url}", flush=True)
    feed = TrainingFeed(v)
    rc = train_once(a, on_step=feed)
    if rc != 0:
        v.stop()
        return rc
    try:
        final_cfg, final, ckpt, _ = load_run(a.out)
        v.chunk = final_cfg.train.chunk_rays
        v.set_model(final, ckpt["step"])
    except NerflabError as e:
        log.warning("the viewer keeps the last copy from training: %s", e)
    return serve_forever(v, a.out)
