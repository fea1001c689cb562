"""``nerflab synth``: the command line of :mod:`synth.dataset` (flags -> RenderConfig)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from tqdm import tqdm

from pipeline.commands.args import positive_int
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.core.machine import SAFETY_FRACTION, ResourceError
from synth.artefacts import SHAKE_FACTOR, CaptureSpec
from synth.dataset import MAX_RES, OutputDirError, RenderConfig, prepare, render_dataset
from synth.layouts import LAYOUTS
from synth.multiscale import SCALES as MULTISCALE_SCALES
from synth.scene import BUILTIN_SCENES, get_scene

# the text of ``nerflab synth --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Render a ground-truth multi-view dataset of a scene with Mitsuba 3.

Reads a built-in scene (--list-scenes lists them) or a .toml/.yaml scene file and
writes the dataset directory --out: the rendered views, transforms.json with the
cameras and train/val/test splits, and the truth (depth, masks, meshes, meta.json)
in the chosen --layout (nerflab by default; blender, nerfstudio, images, capture).
Capture artefacts (exposure and white-balance drift, noise, lens distortion, blur,
defocus, JPEG) are off unless the scene or a flag asks for them. A dataset that is
up to date is not rendered again (--force renders it anyway).

Examples:
  nerflab synth default --out data/default
  nerflab synth capture --res 256 --out data/capture
  nerflab synth default --multiscale --layout blender --out data/multiscale
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = RenderConfig()
    p.add_argument(
        "scene",
        nargs="?",
        default=argparse.SUPPRESS,  # absent: default (or the old --scene's)
        metavar="SCENE",
        help=f"built-in scene ({', '.join(BUILTIN_SCENES)}) or a .toml/.yaml scene file (default: "
        "default)",
    )
    p.add_argument("--scene", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # its old name
    p.add_argument(
        "--out",
        help="output dataset directory (required unless --list-scenes); while it is written, "
        "PARENT/.NAME.lock names the writer and a second synth on it is refused",
    )
    p.add_argument(
        "--res",
        type=positive_int,
        default=d.res,
        help=f"image width = height in pixels, 1 to {MAX_RES} (default {d.res})",
    )
    p.add_argument(
        "--views",
        type=positive_int,
        default=None,
        help=f"number of views, all splits (default: the scene's own, else {d.views}; capture: 48)",
    )
    p.add_argument(
        "--spp",
        type=positive_int,
        default=d.spp,
        help=f"path-tracer samples per pixel (default {d.spp})",
    )
    p.add_argument(
        "--seed", type=int, default=d.seed, help="seed of the renders, rig and splits (default 0)"
    )
    p.add_argument(
        "--max-depth",
        type=positive_int,
        default=d.max_depth,
        help=f"maximum path length (default {d.max_depth})",
    )
    p.add_argument(
        "--allow-large",
        action="store_true",
        help=f"render even when one view is estimated to need more than {SAFETY_FRACTION * 100:.0f}"
        "%% of the available memory (refused by default, before anything is rendered)",
    )
    p.add_argument(
        "--layout",
        choices=LAYOUTS,
        default=None,
        help="nerflab: the full dataset with truth (default, unless the scene names another); "
        "blender: the NeRF-synthetic layout (transforms_{train,val,test}.json, RGBA PNG, no aabb, "
        "no meta.json); nerfstudio: as ns-process-data writes it (depth as 16-bit PNG in mm, "
        "masks, split lists); images: a bare folder of RGB images -- data as it arrives from "
        "elsewhere; capture: the bare folder plus, apart in truth/, the full dataset (the capture "
        "scene's default)",
    )
    cap = p.add_argument_group(
        "capture artefacts (off by default, except in scenes that name theirs, e.g. capture; "
        "each flag overrides the scene's value; their true values go to meta.json)"
    )
    cap.add_argument(
        "--exposure-drift",
        type=float,
        metavar="STOPS",
        help="per-view exposure drift: a gain of 2^U(-STOPS, STOPS)",
    )
    cap.add_argument(
        "--wb-drift",
        type=float,
        metavar="W",
        help="per-view white-balance drift: red and blue multipliers 1 + U(-W, W)",
    )
    cap.add_argument(
        "--noise-shot",
        type=float,
        metavar="V",
        help="sensor shot noise: variance V per unit of linear signal",
    )
    cap.add_argument(
        "--noise-read",
        type=float,
        metavar="S",
        help="sensor read noise: standard deviation S (linear units)",
    )
    cap.add_argument(
        "--distortion",
        type=_four_floats,
        metavar="K1,K2,P1,P2",
        help="OpenCV lens distortion (e.g. --distortion=-0.08,0.012,0,0: mild barrel; the = keeps "
        "a leading minus from reading as a flag); the truth keeps the distorted camera and its "
        "undistorted pinhole",
    )
    cap.add_argument(
        "--motion-blur",
        type=float,
        metavar="PX",
        help="camera motion during the shutter: the target moves PX pixels, random direction per "
        "view",
    )
    cap.add_argument(
        "--blurry-views",
        type=float,
        metavar="FRACTION",
        help=f"this fraction of the views is shaken {SHAKE_FACTOR:g}x harder (frames to reject)",
    )
    cap.add_argument(
        "--aperture",
        type=float,
        metavar="RADIUS",
        help="thin-lens aperture radius in scene units (defocus; 0: pinhole)",
    )
    cap.add_argument(
        "--focus-distance",
        type=float,
        metavar="D",
        help="thin-lens focus distance (default: the rig's distance to its target)",
    )
    cap.add_argument(
        "--clean",
        action="store_true",
        help="no capture artefacts at all, JPEG included, even where the scene names some "
        "(the flags above and --jpeg still apply)",
    )
    cap.add_argument(
        "--jpeg",
        type=int,
        metavar="QUALITY",
        help="with --layout images or capture: JPEG files at this quality (1..100) instead of PNG",
    )
    p.add_argument(
        "--multiscale",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the multi-scale benchmark (mip-NeRF's multi-scale Blender, rendered): every view "
        "also at 1/2, 1/4 and 1/8 of --res with the same camera (files r_000_d1 .. r_000_d3, "
        "each with its own intrinsics and a loss weight lossmult = scale^2), the views split "
        "between a near and a far sphere (camera.far_factor, default 2x the radius), and a "
        "24-frame dolly towards the target (dolly/, transforms_dolly.json) for a flicker metric; "
        "--res must be divisible by 8; nerflab or blender layout; no capture artefacts "
        "(default: the scene's camera.multiscale, else off)",
    )
    p.add_argument(
        "--force", action="store_true", help="render again even if an up-to-date dataset exists"
    )
    p.add_argument("--list-scenes", action="store_true", help="list the built-in scenes and exit")


def run(args: argparse.Namespace) -> int:
    if args.list_scenes:
        for name, fn in BUILTIN_SCENES.items():
            print(f"{name:12s} {(fn.__doc__ or '').strip()}")
        return 0
    if not args.out:
        print("nerflab synth: error: the following arguments are required: --out", file=sys.stderr)
        return EXIT_USER_ERROR
    # a NerflabError of the scene or its settings is printed by pipeline.commands.main
    scene = get_scene(getattr(args, "scene", "default"))
    cfg = RenderConfig(
        res=args.res,
        views=args.views or scene.camera.views or RenderConfig.views,
        spp=args.spp,
        seed=args.seed,
        max_depth=args.max_depth,
        capture=capture_from_args(args, CaptureSpec() if args.clean else scene.capture),
        multiscale=args.multiscale,  # None: the scene's
        **layout_from_args(args, scene),
    )
    prepared = prepare(scene, cfg)
    bars: list = []  # the bar starts with the first view: a refusal before rendering prints none

    # one tick per image: a view (or with multiscale each of its scales, and each dolly frame)
    unit = "image" if prepared.config.multiscale else "view"

    def progress(i: int, n: int) -> None:
        if not args.quiet and not bars:
            bars.append(tqdm(total=n, desc=f"synth {prepared.scene.name}", unit=unit))
        if bars:
            bars[0].update(1)

    try:
        result = render_dataset(
            prepared, args.out, force=args.force, progress=progress, allow_large=args.allow_large
        )
    except NerflabError as e:
        print(f"nerflab synth: error: {e}", file=sys.stderr)
        hint = _hint(e)
        if hint:
            print(f"nerflab synth: {hint}", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        for bar in bars:
            bar.close()
    s = result.splits
    if result.skipped:
        print(f"{result.out_dir}: up to date, nothing rendered (use --force to render again)")
    else:
        scales = (
            f" x {len(MULTISCALE_SCALES)} scales (+ a {len(prepared.dolly)}-frame dolly)"
            if prepared.config.multiscale
            else ""
        )
        print(
            f"{result.out_dir}: {result.n_views} views{scales} of {prepared.scene.name!r} at "
            f"{cfg.res}x{cfg.res}, {cfg.spp} spp, {result.variant}: {result.seconds_total:.1f} s "
            f"({result.seconds_per_view:.2f} s/view); train/val/test = {len(s['train'])}/"
            f"{len(s['val'])}/{len(s['test'])}"
        )
    return 0


CAPTURE_FLAGS = {
    "exposure_drift": "exposure_stops",
    "wb_drift": "white_balance",
    "noise_shot": "noise_shot",
    "noise_read": "noise_read",
    "distortion": "distortion",
    "motion_blur": "motion_blur_px",
    "blurry_views": "blurry_views",
    "aperture": "aperture_radius",
    "focus_distance": "focus_distance",
}


def capture_from_args(args: argparse.Namespace, base: CaptureSpec) -> CaptureSpec:
    """``base`` (the scene's capture, or a clean one) with every capture flag given on the command
    line."""
    given = {
        field: getattr(args, flag)
        for flag, field in CAPTURE_FLAGS.items()
        if getattr(args, flag) is not None
    }
    return dataclasses.replace(base, **given)


def layout_from_args(args: argparse.Namespace, scene) -> dict:
    """``layout`` and ``jpeg_quality``: the flags, else the scene's (the JPEG quality only where the
    layout is a bare folder, and not with ``--clean``: JPEG is a capture artefact like the
    others)."""
    layout = args.layout or scene.layout or "nerflab"
    scene_jpeg = None if args.clean or layout not in ("images", "capture") else scene.jpeg_quality
    jpeg = args.jpeg if args.jpeg is not None else scene_jpeg
    return {"layout": layout, "jpeg_quality": jpeg}


def _four_floats(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected four numbers K1,K2,P1,P2, got {text!r}")
    return values


def _hint(e: NerflabError) -> str | None:
    """The flag that changes the outcome of a refusal, when there is one."""
    if isinstance(e, OutputDirError):
        return "--force replaces it"
    if isinstance(e, ResourceError):
        return "lower --res, or --allow-large renders anyway"
    return None
