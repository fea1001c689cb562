"""``nerflab``: one command, one subcommand per stage, in pipeline order.

Every subcommand is a module of this package with ``add_arguments(parser)`` and
``run(args) -> int``. A :class:`~pipeline.core.errors.NerflabError` that a subcommand lets through
is printed as ``nerflab COMMAND: error: ...`` with exit status 2, and so is an OS error a user fixes
(a full disk, a name too long: :func:`pipeline.core.fsutil.user_os_error_message`); Ctrl-C
(SIGINT) and SIGTERM print one line and exit with 130 and 143. Any other exception is a bug and
keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from importlib.metadata import PackageNotFoundError, version
from types import ModuleType

from pipeline.commands import (
    batch,
    eval,
    export,
    frames,
    geometry_table,
    pose,
    render,
    run,
    summarize,
    synth,
    train,
    view,
)
from pipeline.commands.args import HelpFormatter, add_common_arguments
from pipeline.commands.benchmarks import bench, bench_speed, roofline
from pipeline.commands.studies import ablation, capture_study, multiscale_bench, tradeoff
from pipeline.core.errors import EXIT_USER_ERROR, Interrupted, NerflabError
from pipeline.core.fsutil import refuse_output_over_inputs, user_os_error_message

# (name, module, one line of help), in pipeline order: the stages, what reads a trained run, the
# whole pipeline, the tables of its results, the studies and the benchmarks
COMMANDS: tuple[tuple[str, ModuleType, str], ...] = (
    ("synth", synth, "render a ground-truth multi-view dataset with Mitsuba 3"),
    ("frames", frames, "extract the sharpest frame of each window of a video for the pose stage"),
    ("pose", pose, "recover camera poses with COLMAP and score them against the truth"),
    ("train", train, "train a NeRF on a dataset directory (--view: watch it live)"),
    ("eval", eval, "score novel views against held-out ground truth; write a report"),
    (
        "render",
        render,
        "render test views or a camera path (images, or a video) from a trained run",
    ),
    (
        "export",
        export,
        "a trained run's surface as a mesh (marching cubes) or its depths as a point cloud",
    ),
    (
        "view",
        view,
        "a live web viewer of a trained run: cameras, sparse points, box and the field",
    ),
    (
        "run",
        run,
        "synth -> pose -> train -> eval (or a user's images or video: pose -> train -> eval)",
    ),
    (
        "batch",
        batch,
        "scenes x presets through the pipeline as parallel jobs (Ray), then one summary table",
    ),
    ("summarize", summarize, "one table of every eval below a directory"),
    (
        "geometry-table",
        geometry_table,
        "one table of the geometry scores of every eval below a directory",
    ),
    ("tradeoff", tradeoff, "measure test PSNR/SSIM against training and render time"),
    ("ablation", ablation, "the NeRF paper's ablation study (Table 2) on synth scenes"),
    (
        "capture-study",
        capture_study,
        "what each capture artefact costs and each handling feature buys",
    ),
    (
        "multiscale",
        multiscale_bench,
        "the multi-scale benchmark: anti-aliasing by pixel footprints against points",
    ),
    (
        "bench",
        bench,
        "regression benchmarks against the committed baselines (exit 1 on a regression)",
    ),
    (
        "bench-speed",
        bench_speed,
        "training-step and render speed of the fields, straightforward vs fused",
    ),
    (
        "roofline",
        roofline,
        "this machine's compute and memory limits beside the fields' step costs",
    ),
)

# the words every subcommand uses the same way (docs/cli.md, "Vocabulary"; tests/pipeline/commands/
# test_vocabulary.py checks every parser against it): flag -> what it means
VOCABULARY: tuple[tuple[str, str], ...] = (
    (
        "INPUT (positional)",
        "what a command reads: a dataset (pose, train), a video (frames), a run (eval, render, "
        "export, view), a scene (synth) or a directory of results (summarize, geometry-table); "
        "run, batch and the studies make their own inputs and choose them with --scene, --scenes, "
        "--images or --video",
    ),
    (
        "--out",
        "what a command writes: a directory, or a file where it writes one file (render: a "
        "directory of images, or a .mp4/.webm video); defaulted under runs/ where a command can "
        "name it itself, else required; export, which writes two kinds of file, names them "
        "--mesh and --points",
    ),
    ("--preset", "the training preset (the model and its budget), checked before any work"),
    ("--iters", "training steps (default: the preset's)"),
    ("--minutes", "stop each training after this many minutes"),
    ("--seed", "the seed of the command's randomness (run: synth's and the training's)"),
    (
        "--res",
        "image size in pixels: width = height of synth's square views; the longer side where a "
        "command resizes what it renders (render, view)",
    ),
    ("--grid-res", "grid size: samples along the longest side of a box (export, eval)"),
    ("--frames", "how many frames a command writes: kept from a video, or along a camera path"),
    ("--views", "how many views a dataset has"),
    ("--scene, --scenes", "a built-in scene or a .toml/.yaml scene file; a comma-separated list"),
    ("--spp", "path-tracer samples per pixel of synth's renders"),
    ("--truth", "a dataset with the true cameras, to score recovered poses (never used to pose)"),
    ("--no-videos", "no orbit and depth videos in the eval report"),
    ("--port", "the live viewer's port on localhost"),
    ("--quick", "a small version of a study or benchmark: minutes, not hours"),
    (
        "--workers, --no-ray, --ray-address, --cpus-per-job, --gpus-per-job, --max-retries",
        "how the jobs of batch, the studies and bench run: on Ray, or one after the other here",
    ),
    ("--limit", "only the first N views"),
    ("--data", "the dataset a run is read against (default: the one it was trained on)"),
    ("--force", "redo work whose output exists (synth: render again; run: redo stale steps)"),
    (
        "--allow-large",
        "go ahead with work estimated to need more memory than is available (synth, train, "
        "export); render, eval and view follow the setting the run was trained with",
    ),
    ("--allow-outside-root", "read files a dataset names outside its own directory"),
    ("--allow-other-data", "eval: score a run on a dataset other than the one it trained on"),
    ("--camera-model", "a camera model as COLMAP spells it (PINHOLE, RADIAL, ...; any case)"),
    ("--dry-run", "print the jobs, their resources and estimates; run nothing"),
    ("-q, --quiet", "no progress bars (every subcommand, before or after its name)"),
    ("-v, --verbose", "debug logging (every subcommand, before or after its name)"),
)

# the flags renamed to the vocabulary: (command, old, new); the old name is still read, not shown
RENAMED: tuple[tuple[str, str, str], ...] = (
    ("synth", "--scene", "SCENE"),
    ("render", "--video", "--out"),
    ("render", "--max-side", "--res"),
    ("view", "--moving-side", "--res"),
    ("export", "--resolution", "--grid-res"),
    ("eval", "--geometry-resolution", "--grid-res"),
    ("eval", "--force", "--allow-other-data"),
    ("summarize", "OUT", "--out"),
    ("geometry-table", "OUT", "--out"),
)

PYTHON_OF_REFERENCE = "3.11"  # argparse's help layout differs between Python versions


def _version() -> str:
    try:
        return version("nerflab")
    except PackageNotFoundError:
        return "unknown (not installed)"


# the options that name what a command reads, and how its messages call them
INPUT_OPTIONS = {
    "data_dir": "DATA_DIR",
    "run_dir": "RUN_DIR",
    "data": "--data",
    "video": "the video",
    "images": "--images",
    "truth": "--truth",
}


def refuse_output_over_inputs_of(args: argparse.Namespace) -> None:
    """A command's ``--out`` checked against every input it names
    (:func:`pipeline.core.fsutil.refuse_output_over_inputs`)."""
    out = getattr(args, "out", None)
    if not out:
        return
    inputs = {
        label: getattr(args, dest)
        for dest, label in INPUT_OPTIONS.items()
        if isinstance(getattr(args, dest, None), (str, os.PathLike))
    }
    refuse_output_over_inputs(out, inputs)


def build_parser() -> argparse.ArgumentParser:
    """The ``nerflab`` parser: every subcommand with its user-facing description, its options'
    defaults shown, and ``-q``/``-v`` accepted before or after its name."""
    parser = argparse.ArgumentParser(
        prog="nerflab",
        description="Multi-view capture-to-NeRF pipeline: synth -> pose -> train -> eval.",
        epilog="Each command lists its options with --help. A first run, a few minutes long:\n"
        "  nerflab run --scene default --minutes 2",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=f"nerflab {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module, help_text in COMMANDS:
        p = sub.add_parser(
            name, help=help_text, description=module.DESCRIPTION, formatter_class=HelpFormatter
        )
        module.add_arguments(p)
        add_common_arguments(p)
        p.set_defaults(func=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        with sigterm_raises():
            refuse_output_over_inputs_of(args)
            return args.func(args)
    except NerflabError as e:
        print(f"nerflab {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as e:
        return interrupted(args.command, e)
    except OSError as e:
        message = user_os_error_message(e, getattr(args, "out", None))
        if message is None:
            raise
        print(f"nerflab {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USER_ERROR


def _raise_interrupted(signum: int, frame) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def sigterm_raises():
    """SIGTERM raises :class:`~pipeline.core.errors.Interrupted` inside (as Ctrl-C raises
    ``KeyboardInterrupt``), so every cleanup runs; the handler before is restored on exit. Left
    alone where SIGTERM is ignored or handled already, or outside the main thread."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL
    ):
        yield
        return
    signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def interrupted(command: str, e: KeyboardInterrupt) -> int:
    """Print the one line of a command stopped by a signal; its exit status (128 + the signal)."""
    signum = getattr(e, "signum", signal.SIGINT)
    what = str(e) or "unfinished outputs were not kept"
    print(
        f"nerflab {command}: interrupted by {signal.Signals(signum).name}: {what}", file=sys.stderr
    )
    return 128 + signum


def vocabulary_markdown() -> list[str]:
    """The "Vocabulary" section of docs/cli.md: :data:`VOCABULARY` and :data:`RENAMED`."""
    out = [
        "## Vocabulary",
        "",
        "Every subcommand uses these words the same way; a test checks every parser against "
        "this list.",
        "",
        "| word | meaning |",
        "|---|---|",
    ]
    out += [f"| `{flag}` | {meaning} |" for flag, meaning in VOCABULARY]
    out += [
        "",
        "Renamed flags are still read under their old names (scripts keep working), but no "
        "longer shown:",
        "",
        "| command | old | now |",
        "|---|---|---|",
    ]
    out += [f"| {cmd} | `{old}` | `{new}` |" for cmd, old, new in RENAMED]
    return out


def reference_markdown() -> str:
    """docs/cli.md: every subcommand's ``--help``, generated from the parsers (100 columns)."""
    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # argparse wraps help to the terminal's width
    try:
        parser = build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        out = [
            "# nerflab command reference",
            "",
            "Generated from the argument parsers by `make docs` "
            f"(`pipeline.commands.main.reference_markdown`, Python {PYTHON_OF_REFERENCE}); "
            "a test fails when it drifts.",
            "",
            "```",
            parser.format_help().rstrip(),
            "```",
            "",
            *vocabulary_markdown(),
        ]
        for name, _, help_text in COMMANDS:
            out += ["", f"## nerflab {name}", "", help_text, "", "```"]
            out += [sub.choices[name].format_help().rstrip(), "```"]
        return "\n".join(out) + "\n"
    finally:
        if saved is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = saved
