"""``nerflab view``: the command line of :func:`pipeline.viewer.server.open_run_viewer`."""

from __future__ import annotations

import argparse
import sys
import time

from pipeline.commands.args import add_renamed, positive_int
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.viewer.server import FieldViewer, ViewerConfig, open_run_viewer

# the text of ``nerflab view --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Serve a live web viewer of a trained run on localhost, until Ctrl-C.

The page shows the training cameras (click one to look through it), the pose
stage's sparse points where the dataset has them, the run's box, and the field
rendered from the browser's camera: small while the camera moves, refined once it
stays still. Needs the viser package.

Example:
  nerflab view runs/default --port 8080
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument(
        "--port",
        type=int,
        default=ViewerConfig.port,
        help="port on localhost (default 8080; the next free one when busy)",
    )
    p.add_argument("--data", help="dataset directory (default: the one the run was trained on)")
    p.add_argument(
        "--res",
        type=positive_int,
        default=ViewerConfig.moving_side,
        help="the render's pixels along its longer side while the camera moves, refined once it "
        f"stays still (default {ViewerConfig.moving_side})",
    )
    add_renamed(p, "--moving-side", "--res", type=positive_int)


def serve_forever(v: FieldViewer, what: str) -> int:
    print(f"{what}: viewer at {v.url} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        v.stop()
    return 0


def run(a: argparse.Namespace) -> int:
    """``nerflab view RUN``: serve the viewer of a trained run until Ctrl-C."""
    cfg = ViewerConfig(port=a.port, moving_side=a.res)
    try:
        v = open_run_viewer(a.run_dir, a.data, cfg)
    except NerflabError as e:
        print(f"nerflab view: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    return serve_forever(v, a.run_dir)
