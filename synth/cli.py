"""``nerflab synth`` / ``python -m synth``: render a ground-truth dataset of a scene."""

from __future__ import annotations

import argparse
import logging
import sys

from tqdm import tqdm

from pipeline.core.errors import EXIT_USER_ERROR, NerflabError

from .dataset import OutputDirError, RenderConfig, prepare, render_dataset
from .layouts import LAYOUTS
from .scene import BUILTIN_SCENES


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = RenderConfig()
    p.add_argument("--scene", default="default",
                   help=f"built-in scene ({', '.join(BUILTIN_SCENES)}) or a .toml/.yaml scene file (default: default)")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--res", type=int, default=d.res, help=f"image width = height in pixels (default {d.res})")
    p.add_argument("--views", type=int, default=d.views, help=f"number of views, all splits (default {d.views})")
    p.add_argument("--spp", type=int, default=d.spp, help=f"path-tracer samples per pixel (default {d.spp})")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the renders, rig and splits (default 0)")
    p.add_argument("--max-depth", type=int, default=d.max_depth, help=f"maximum path length (default {d.max_depth})")
    p.add_argument("--layout", choices=LAYOUTS, default=d.layout,
                   help="nerflab: the full dataset with truth (default); blender: the NeRF-synthetic layout "
                        "(transforms_{train,val,test}.json, RGBA PNG, no aabb, no meta.json); images: a bare "
                        "folder of RGB images -- data as it arrives from elsewhere")
    p.add_argument("--force", action="store_true", help="render again even if an up-to-date dataset exists")
    p.add_argument("--list-scenes", action="store_true", help="list the built-in scenes and exit")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.list_scenes:
        for name, fn in BUILTIN_SCENES.items():
            print(f"{name:12s} {(fn.__doc__ or '').strip()}")
        return 0
    cfg = RenderConfig(res=args.res, views=args.views, spp=args.spp, seed=args.seed, max_depth=args.max_depth,
                       layout=args.layout)
    try:
        prepared = prepare(args.scene, cfg)
    except NerflabError as e:
        print(f"nerflab synth: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    bar = None if args.quiet else tqdm(total=cfg.views, desc=f"synth {prepared.scene.name}", unit="view")

    def progress(i: int, n: int) -> None:
        if bar is not None:
            bar.update(1)

    try:
        result = render_dataset(prepared, args.out, force=args.force, progress=progress)
    except NerflabError as e:
        print(f"nerflab synth: error: {e}", file=sys.stderr)
        if isinstance(e, OutputDirError):
            print("nerflab synth: --force replaces it", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        if bar is not None:
            bar.close()
    s = result.splits
    if result.skipped:
        print(f"{result.out_dir}: up to date, nothing rendered (use --force to render again)")
    else:
        print(f"{result.out_dir}: {result.n_views} views of {prepared.scene.name!r} at {cfg.res}x{cfg.res}, "
              f"{cfg.spp} spp, {result.variant}: {result.seconds_total:.1f} s ({result.seconds_per_view:.2f} s/view); "
              f"train/val/test = {len(s['train'])}/{len(s['val'])}/{len(s['test'])}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m synth", description=__doc__)
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run(args)
