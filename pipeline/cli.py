"""``nerflab``: one command, one sub-command per stage."""

from __future__ import annotations

import argparse
import logging
import sys

from nerf import cli as nerf_cli
from pipeline import eval_cli
from pipeline import run as run_mod
from pipeline.pose import cli as pose_cli
from pipeline.studies.ablation import main as ablation_main
from pipeline.studies.tradeoff import main as tradeoff_main
from synth import cli as synth_cli


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nerflab", description="Multi-view capture-to-NeRF pipeline.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("synth", help="render a ground-truth multi-view dataset with Mitsuba 3",
                       description=synth_cli.__doc__)
    synth_cli.add_arguments(p)
    p.set_defaults(func=synth_cli.run)

    p = sub.add_parser("train", help="train a NeRF on a dataset directory", description=nerf_cli.__doc__)
    nerf_cli.add_train_arguments(p)
    p.set_defaults(func=nerf_cli.run_train)
    p = sub.add_parser("render", help="render test views or a spiral from a trained run")
    nerf_cli.add_render_arguments(p)
    p.set_defaults(func=nerf_cli.run_render)

    p = sub.add_parser("tradeoff", help="measure test PSNR/SSIM against training and render time",
                       add_help=False)
    p.set_defaults(func=None)
    p = sub.add_parser("ablation", help="the NeRF paper's ablation study (Table 2) on synth scenes",
                       add_help=False)
    p.set_defaults(func=None)

    p = sub.add_parser("pose", help="recover camera poses with COLMAP and score them against the truth",
                       description=pose_cli.__doc__)
    pose_cli.add_arguments(p)
    p.set_defaults(func=pose_cli.run)

    p = sub.add_parser("eval", help="score novel views against held-out ground truth; write a report",
                       description=eval_cli.__doc__)
    eval_cli.add_arguments(p)
    p.set_defaults(func=eval_cli.run)

    p = sub.add_parser("run", help="synth -> pose -> train -> eval, skipping steps that are up to date",
                       description=run_mod.__doc__)
    run_mod.add_arguments(p)
    p.set_defaults(func=run_mod.run)

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "tradeoff":  # its own parser (it re-invokes itself per configuration)

        return tradeoff_main(argv[1:])
    if argv and argv[0] == "ablation":
        return ablation_main(argv[1:])
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
