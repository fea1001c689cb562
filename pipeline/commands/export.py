"""``nerflab export``: a run's mesh or point cloud (:mod:`nerf.export.mesh`), its outputs
checked before any work and written atomically."""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
import time
from pathlib import Path

from nerf.export.mesh import ExportConfig, check_export, export_mesh, export_points
from nerf.inference import open_run
from pipeline.commands.args import add_renamed, non_negative_int, positive_float, positive_int
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.core.fsutil import NotWritableError, atomic_path, write_json_atomic
from pipeline.core.machine import ResourceError
from pipeline.core.meshio import MESH_SUFFIXES, write_mesh, write_points

# the text of ``nerflab export --help`` (for users: no markup, no internal names)
DESCRIPTION = """\
Export a trained run's surface as a mesh, or its depths as a point cloud.

Mesh (--mesh OUT; the format follows the extension: .ply, .obj, .glb, ...): the
density sampled on a grid of --grid-res samples along the longest side of the
run's box (or of --bounds, in the run's world units), marching cubes at the
iso-level, vertex colours from the field. --level auto is the density at which one
grid cell stops half of the light (ln 2 / grid spacing, per unit length); a number
is a density per world unit. Only the faces some training view sees are kept (on
the surface its depth through the grid shows: the inside of a closed object and
what renders transparent are dropped; --keep-hidden keeps them), then the largest
pieces that hold 99% of that area and, of those, the connected components that
hold 99.9% (--largest). OUT.json beside it (mesh.ply.json) records what was
dropped and why. A grid estimated not to fit in memory is refused before any is
sampled (--allow-large goes ahead); files are written whole or not at all.
Point cloud (--points OUT.ply): the expected depth of every training pixel whose
rendered opacity is at least 0.5, coloured by the training image.

Both are in the run's frame: a run trained on the pose stage's cameras is in the
reconstruction's frame (the mesh nerflab eval writes is mapped into the truth's).

Examples:
  nerflab export runs/default --mesh default.ply --grid-res 256
  nerflab export runs/default --points points.ply --max-points 200000
"""


def _auto_or(parse, what: str):
    """An argparse type: ``"auto"`` (None) or what ``parse`` reads, named ``what`` in the error."""

    def read(text: str):
        if text == "auto":
            return None
        try:
            return parse(text)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"must be 'auto' or {what} ({e})") from None

    return read


_level = _auto_or(positive_float, "a density")
_largest = _auto_or(non_negative_int, "a count")


def _bounds(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be six numbers X0,Y0,Z0,X1,Y1,Z1, got {text!r}"
        ) from None
    if len(v) == 6 and not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"must be six finite numbers, got {text!r}")
    if len(v) != 6 or not all(h > lo for lo, h in zip(v[:3], v[3:])):
        raise argparse.ArgumentTypeError(
            f"must be six numbers X0,Y0,Z0,X1,Y1,Z1 with X0 < X1 etc., got {text!r}"
        )
    return tuple(v[:3]), tuple(v[3:])


def refuse_unwritable(path: str, suffixes: tuple[str, ...], flag: str) -> None:
    """Refuse, before any work, an output file ``path`` that cannot be written: an unknown suffix,
    a directory at ``path``, a file in the way of its directory, a directory this user cannot
    write (:class:`~pipeline.core.fsutil.NotWritableError`)."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise NotWritableError(
            f"{path}: unknown format {p.suffix!r} for {flag}; name a file ending in "
            f"{', '.join(suffixes)}"
        )
    if p.is_dir():
        raise NotWritableError(f"{path}: is a directory; {flag} names the file to write")
    parent = next(a for a in (p.absolute().parent, *p.absolute().parents) if a.exists())
    if not parent.is_dir():
        raise NotWritableError(
            f"{path}: cannot be made, {parent} is a file, not a directory; choose another place"
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise NotWritableError(
            f"{path}: cannot be written, {parent} is not writable by this user (or read-only); "
            "choose another place"
        )


def refuse_outputs(a: argparse.Namespace) -> None:
    """:func:`refuse_unwritable` for ``--mesh``, its record and ``--points``; and the two the
    same file."""
    if a.mesh:
        refuse_unwritable(a.mesh, MESH_SUFFIXES, "--mesh")
        if Path(record_path(a.mesh)).is_dir():
            raise NotWritableError(
                f"{record_path(a.mesh)}: is a directory, where the record of the mesh goes; "
                "move it or choose another --mesh"
            )
    if a.points:
        refuse_unwritable(a.points, (".ply",), "--points")
    if a.mesh and a.points and Path(a.mesh).absolute() == Path(a.points).absolute():
        raise NotWritableError(f"{a.mesh}: named by both --mesh and --points; give two files")


def write_failure(path: str, e: OSError) -> str:
    """The message of an ``OSError`` while writing ``path`` (nothing was replaced: the writes
    are atomic)."""
    why = "the disk is full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
    return (
        f"{path}: cannot be written ({why}); the file is left as it was (or absent): free space "
        "or choose another place"
    )


def write_mesh_and_record(path: str, mesh, info: dict) -> None:
    """The mesh at ``path`` and its record beside it, each whole or not at all; the record is
    renamed into place only after the mesh is (an old record never describes a new mesh)."""
    try:
        with atomic_path(record_path(path)) as record:
            write_json_atomic(record, info)
            write_mesh(path, mesh.vertices, mesh.faces, mesh.colours, mesh.normals)
    except OSError as e:
        raise NotWritableError(write_failure(path, e)) from e


def write_point_file(path: str, pc) -> None:
    """The point cloud at ``path``, whole or not at all."""
    try:
        write_points(path, pc.points, pc.colours)
    except OSError as e:
        raise NotWritableError(write_failure(path, e)) from e


def record_path(mesh_path: str) -> str:
    """Where the record of a mesh export goes: beside it, ``OUT.json``."""
    return f"{mesh_path}.json"


def dropped_line(dropped: dict) -> str:
    """One line of what the export dropped (``info["dropped"]`` of
    :func:`nerf.export.mesh.export_mesh`)."""
    parts = []
    u = dropped.get("unseen")
    if u:
        parts.append(
            f"{u['faces_dropped']} seen by no training view ({u['area_dropped']:.1%} of the area)"
        )
    g = dropped["small_groups"]
    if g["faces_dropped"] and "groups" in g:
        parts.append(
            f"{g['faces_dropped']} in {g['groups'] - g['kept']} of {g['groups']} pieces beyond "
            f"the largest ({g['area_dropped']:.2%} of the rest)"
        )
    elif g["faces_dropped"]:
        parts.append(f"{g['faces_dropped']} in the smaller pieces")
    k = dropped.get("specks")
    if k and k["faces_dropped"]:
        parts.append(
            f"{k['faces_dropped']} in {k['groups'] - k['kept']} specks "
            f"({k['area_dropped']:.2%} of the rest)"
        )
    return f"of {dropped['marching_cubes_faces']} marching-cubes faces, dropped: " + (
        "; ".join(parts) or "none"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run directory written by nerflab train")
    p.add_argument(
        "--mesh", metavar="OUT", help=f"write the surface here ({', '.join(MESH_SUFFIXES)})"
    )
    p.add_argument(
        "--points", metavar="OUT.ply", help="write the training views' depth points here"
    )
    p.add_argument(
        "--grid-res",
        type=positive_int,
        default=256,
        help="grid samples along the longest side of the box (default 256; 512 needs up to ~3 GB)",
    )
    add_renamed(p, "--resolution", "--grid-res", type=positive_int)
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
        "--keep-hidden",
        action="store_true",
        help="keep the faces no training view sees too (the inside of a closed object)",
    )
    p.add_argument(
        "--seen-tolerance",
        type=positive_float,
        default=2.0,
        metavar="CELLS",
        help="a vertex is seen when it lies within this many grid cells of a training view's "
        "depth (default 2)",
    )
    p.add_argument(
        "--min-views",
        type=positive_int,
        default=1,
        help="keep the faces at least this many training views see (default 1)",
    )
    p.add_argument(
        "--largest",
        type=_largest,
        default=None,
        help="pieces kept (connected components, those within 8 grid cells merged): auto "
        "(default), the largest that together hold 99%% of the area, then their largest "
        "components holding 99.9%% of it; N, the N with most faces; 0, all",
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
        "--max-points",
        type=positive_int,
        default=1_000_000,
        help="point cloud size (default 1000000)",
    )
    p.add_argument(
        "--allow-large",
        action="store_true",
        help="export a grid estimated to need more than 80%% of the available memory anyway",
    )


def config_from_args(a: argparse.Namespace) -> ExportConfig:
    """The :class:`~nerf.export.mesh.ExportConfig` the flags ask for."""
    return ExportConfig(
        resolution=a.grid_res,
        level=a.level,
        bounds=a.bounds,
        keep="all" if a.keep_hidden else "seen",
        seen_tolerance=a.seen_tolerance,
        min_views=a.min_views,
        largest=a.largest,
        colour=a.colour,
        occupancy=not a.no_occupancy,
        max_points=a.max_points,
        allow_large=a.allow_large,
    )


def run(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    if not a.mesh and not a.points:
        print(
            "nerflab export: error: nothing to write: give --mesh OUT and/or --points OUT.ply",
            file=sys.stderr,
        )
        return EXIT_USER_ERROR
    cfg = config_from_args(a)
    try:
        refuse_outputs(a)
        run_ = open_run(a.run_dir)
        if a.mesh:
            check_export(run_, cfg)  # bounds and memory, before the progress bar shows
            bar = tqdm(
                desc="density grid", unit="pt", unit_scale=True, disable=a.quiet, file=sys.stderr
            )
            t0 = time.perf_counter()
            mesh, info = export_mesh(run_, cfg, progress=bar.update)
            bar.close()
            write_mesh_and_record(a.mesh, mesh, info)
            print(
                f"{a.mesh}: {info['n_vertices']} vertices, {info['n_faces']} faces; grid "
                f"{'x'.join(map(str, info['grid_shape']))} spacing {info['spacing']:.4g}, level "
                f"{info['level']:.4g} ({info['level_rule']}); {time.perf_counter() - t0:.1f} s "
                f"(grid {info['grid_s']:.1f} s, surface {info['surface_s']:.1f} s, colours "
                f"{info['colour_s']:.1f} s)"
            )
            print(dropped_line(info["dropped"]) + f"; record: {record_path(a.mesh)}")
            if not a.quiet:
                print(json.dumps({k: info[k] for k in ("box", "level", "spacing")}))
        if a.points:
            bar = tqdm(desc="training views", unit="view", disable=a.quiet, file=sys.stderr)
            pc = export_points(run_, cfg, progress=bar.update)
            bar.close()
            write_point_file(a.points, pc)
            print(f"{a.points}: {len(pc.points)} points")
    except NerflabError as e:
        print(f"nerflab export: error: {e}", file=sys.stderr)
        if isinstance(e, ResourceError):
            print(
                "nerflab export: lower --grid-res or narrow --bounds; --allow-large exports anyway",
                file=sys.stderr,
            )
        return EXIT_USER_ERROR
    return 0
