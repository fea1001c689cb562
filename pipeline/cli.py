"""``nerflab``: one command, one sub-command per stage.

Every sub-command is a module with ``add_arguments(parser)`` and a function taking the parsed
arguments and returning the exit status. A :class:`~pipeline.core.errors.NerflabError` that a
sub-command lets through is printed as ``nerflab COMMAND: error: ...`` with exit status 2; any
other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from nerf import cli as nerf_cli
from pipeline import batch, eval_cli, export_cli, video, video_out, viewer
from pipeline import run as run_mod
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.pose import cli as pose_cli
from pipeline.studies import ablation, capture, tradeoff
from synth import cli as synth_cli

# (name, help, add_arguments, run, description)
COMMANDS = (
    ("synth", "render a ground-truth multi-view dataset with Mitsuba 3", synth_cli.add_arguments, synth_cli.run,
     synth_cli.__doc__),
    ("train", "train a NeRF on a dataset directory (--view: watch it live)", viewer.add_train_arguments,
     viewer.run_train, nerf_cli.__doc__),
    ("render", "render test views or a camera path (images, or a video) from a trained run",
     video_out.add_render_arguments, video_out.run_render, video_out.__doc__),
    ("tradeoff", "measure test PSNR/SSIM against training and render time", tradeoff.add_arguments,
     tradeoff.run_args, tradeoff.__doc__),
    ("ablation", "the NeRF paper's ablation study (Table 2) on synth scenes", ablation.add_arguments,
     ablation.run_args, ablation.__doc__),
    ("capture-study", "what each capture artefact costs and each handling feature buys", capture.add_arguments,
     capture.run_args, capture.__doc__),
    ("pose", "recover camera poses with COLMAP and score them against the truth", pose_cli.add_arguments,
     pose_cli.run, pose_cli.__doc__),
    ("eval", "score novel views against held-out ground truth; write a report", eval_cli.add_arguments,
     eval_cli.run, eval_cli.__doc__),
    ("export", "a trained run's surface as a mesh (marching cubes) or its depths as a point cloud",
     export_cli.add_arguments, export_cli.run, export_cli.__doc__),
    ("batch", "scenes x presets through the pipeline as parallel jobs (Ray), then one summary table",
     batch.add_arguments, batch.run, batch.__doc__),
    ("view", "a live web viewer of a trained run: cameras, sparse points, box and the field (viser)",
     viewer.add_arguments, viewer.run, viewer.__doc__),
    ("frames", "extract the sharpest frame of each window of a video for the pose stage", video.add_arguments,
     video.run, video.__doc__),
    ("run", "synth -> pose -> train -> eval (or a user's images or video: pose -> train -> eval), skipping "
            "steps that are up to date", run_mod.add_arguments, run_mod.run, run_mod.__doc__),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nerflab", description="Multi-view capture-to-NeRF pipeline.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, help_text, add_arguments, run, description in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=description,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_arguments(p)
        p.set_defaults(func=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except NerflabError as e:
        print(f"nerflab {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
