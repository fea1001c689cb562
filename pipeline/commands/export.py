"""Export a trained run's surface as a mesh, or its depths as a point cloud.

Mesh (--mesh OUT; the format follows the extension: .ply, .obj, .glb, ...): the
density sampled on a grid of --resolution samples along the longest side of the
run's box (or of --bounds, in the run's world units), marching cubes at the
iso-level, vertex colours from the field. --level auto is the density at which one
grid cell stops half of the light (ln 2 / grid spacing, per unit length); a number
is a density per world unit.
Point cloud (--points OUT.ply): the expected depth of every training pixel whose
rendered opacity is at least 0.5, coloured by the training image.

Both are in the run's frame: a run trained on the pose stage's cameras is in the
reconstruction's frame (the mesh nerflab eval writes is mapped into the truth's).

Examples:
  nerflab export runs/default --mesh default.ply --resolution 256
  nerflab export runs/default --points points.ply --max-points 200000
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from nerf.export.mesh import ExportConfig, export_mesh, export_points
from nerf.inference import open_run
from pipeline.commands.args import non_negative_int, positive_float, positive_int
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.core.meshio import MESH_SUFFIXES, write_mesh, write_points


def _level(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        return positive_float(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a density ({e})") from None


def _bounds(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be six numbers X0,Y0,Z0,X1,Y1,Z1, got {text!r}"
        ) from None
    if len(v) != 6 or not all(h > lo for lo, h in zip(v[:3], v[3:])):
        raise argparse.ArgumentTypeError(
            f"must be six numbers X0,Y0,Z0,X1,Y1,Z1 with X0 < X1 etc., got {text!r}"
        )
    return tuple(v[:3]), tuple(v[3:])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument(
        "--mesh", metavar="OUT", help=f"write the surface here ({', '.join(MESH_SUFFIXES)})"
    )
    p.add_argument(
        "--points", metavar="OUT.ply", help="write the training views' depth points here"
    )
    p.add_argument(
        "--resolution",
        type=positive_int,
        default=256,
        help="grid samples along the longest side of the box (default 256; 512 needs ~2 GB)",
    )
    p.add_argument(
        "--level",
        type=_level,
        default=None,
        help="iso-level: auto (ln 2 / grid spacing, default) or a density per world unit",
    )
    p.add_argument(
        "--bounds", type=_bounds, help="the region X0,Y0,Z0,X1,Y1,Z1 (default: the run's box)"
    )
    p.add_argument(
        "--largest",
        type=non_negative_int,
        default=0,
        help="keep only the N connected components with most faces (default 0: all)",
    )
    p.add_argument(
        "--colour",
        choices=["normal", "views", "none"],
        default="normal",
        help="vertex colours: rendered along the normal (default), the mean of the training views "
        "that see the vertex, or none",
    )
    p.add_argument(
        "--no-occupancy",
        action="store_true",
        help="hash-grid model: also keep density in cells its occupancy grid marks empty",
    )
    p.add_argument(
        "--max-points", type=positive_int, default=1_000_000, help="point cloud size (default 1e6)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    if not a.mesh and not a.points:
        print(
            "nerflab export: error: nothing to write: give --mesh OUT and/or --points OUT.ply",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    cfg = ExportConfig(
        resolution=a.resolution,
        level=a.level,
        bounds=a.bounds,
        largest=a.largest,
        colour=a.colour,
        occupancy=not a.no_occupancy,
        max_points=a.max_points,
    )
    try:
        run_ = open_run(a.run_dir)
        if a.mesh:
            bar = tqdm(
                desc="density grid", unit="pt", unit_scale=True, disable=a.quiet, file=sys.stderr
            )
            t0 = time.perf_counter()
            mesh, info = export_mesh(run_, cfg, progress=bar.update)
            bar.close()
            write_mesh(a.mesh, mesh.vertices, mesh.faces, mesh.colours, mesh.normals)
            print(
                f"{a.mesh}: {info['n_vertices']} vertices, {info['n_faces']} faces; grid "
                f"{'x'.join(map(str, info['grid_shape']))} spacing {info['spacing']:.4g}, level "
                f"{info['level']:.4g} ({info['level_rule']}); {time.perf_counter() - t0:.1f} s "
                f"(grid {info['grid_s']:.1f} s, surface {info['surface_s']:.1f} s, colours "
                f"{info['colour_s']:.1f} s)"
            )
            if not a.quiet:
                print(json.dumps({k: info[k] for k in ("box", "level", "spacing")}))
        if a.points:
            bar = tqdm(desc="training views", unit="view", disable=a.quiet, file=sys.stderr)
            pc = export_points(run_, cfg, progress=bar.update)
            bar.close()
            write_points(a.points, pc.points, pc.colours)
            print(f"{a.points}: {len(pc.points)} points")
    except NerflabError as e:
        print(f"nerflab export: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    return 0
