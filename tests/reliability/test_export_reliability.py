"""``nerflab export``: written whole or not at all, refused before work when it cannot be done.

A full disk or a read-only directory leaves the old mesh (or none) and one line with exit 2; an
output that is a directory, has an unknown suffix or sits under a file is refused before the run is
opened; a grid that cannot fit in memory and bounds that are not finite, or absurdly far out, are
refused before any sample is taken. The run is a stand-in (its box is all these paths read) and
the grid a cone of density: nothing here trains or samples a field.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from nerf.export import mesh as E
from nerf.types import SceneBox
from pipeline.commands import export as X
from pipeline.commands.main import main
from pipeline.core import machine
from pipeline.core.machine import ResourceError

GiB = 2**30
BOX = SceneBox((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def cone_grid(density, box, lo, hi, resolution, *a, **k) -> E.DensityGrid:
    """A stand-in for :func:`nerf.export.mesh.sample_density`: ``2 - 2 |x|`` on 12^3 samples over
    the box, whatever the resolution (its iso-surface at 1 is the sphere of radius 1/2)."""
    x = np.linspace(-1.0, 1.0, 12)
    r = np.linalg.norm(np.stack(np.meshgrid(x, x, x, indexing="ij"), -1), axis=-1)
    return E.DensityGrid((2 - 2 * r).astype(np.float32), np.full(3, -1.0), 2 / 11)


@pytest.fixture
def fake_run(tmp_path, monkeypatch):
    """``open_run`` gives a stand-in run with :data:`BOX` (all that the export reads of it with
    the flags of :func:`export`), the grid is :func:`cone_grid`; 8 GiB are available."""
    run = SimpleNamespace(model=SimpleNamespace(box=BOX, density_fn=lambda occupancy: None))
    run.model.background = SimpleNamespace(device="cpu")
    run.run_dir, run.autocast = tmp_path / "run", None
    opened = []

    def open_run(path):
        opened.append(path)
        return run

    monkeypatch.setattr(X, "open_run", open_run)
    monkeypatch.setattr(E, "sample_density", cone_grid)
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 8 * GiB)
    return SimpleNamespace(run=run, opened=opened, dir=tmp_path / "out")


def export(*args) -> list[str]:
    """``nerflab export`` of the stand-in run: every face, no colours (nothing renders)."""
    return ["export", "run", "-q", "--keep-hidden", "--colour", "none", "--level", "1"] + [
        str(a) for a in args
    ]


def leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


def failing_write(monkeypatch, code: int):
    """Every mesh write puts 10 bytes in its file, then fails with ``OSError(code)``."""

    def write(self, file_obj=None, file_type=None, **kw):
        Path(file_obj).write_bytes(b"ply\n012345")
        raise OSError(code, "No space left on device" if code == errno.ENOSPC else "Read-only")

    monkeypatch.setattr(trimesh.Trimesh, "export", write)


@pytest.mark.parametrize(
    "code, why", [(errno.ENOSPC, "the disk is full"), (errno.EROFS, "Read-only")]
)
def test_a_failed_write_leaves_the_old_mesh_and_its_record_and_no_traceback(
    fake_run, monkeypatch, capsys, code, why
):
    """On the old code the OSError escaped as a traceback and left a truncated mesh."""
    out = fake_run.dir
    out.mkdir()
    (out / "m.ply").write_bytes(b"old mesh")
    (out / "m.ply.json").write_text('{"old": true}')
    failing_write(monkeypatch, code)
    assert main(export("--mesh", out / "m.ply")) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"nerflab export: error: {out / 'm.ply'}: cannot be written ({why}"), err
    assert (out / "m.ply").read_bytes() == b"old mesh"
    assert json.loads((out / "m.ply.json").read_text()) == {"old": True}
    assert leftovers(out) == ["m.ply", "m.ply.json"]  # no temporary left


def test_a_full_disk_leaves_no_mesh_where_there_was_none(fake_run, monkeypatch, capsys):
    failing_write(monkeypatch, errno.ENOSPC)
    assert main(export("--mesh", fake_run.dir / "m.glb")) == 2
    assert "the disk is full" in capsys.readouterr().err
    assert leftovers(fake_run.dir) == []  # no 0-byte or 10-byte mesh, no record


def test_a_full_disk_writing_points_leaves_none(tmp_path, monkeypatch):
    """The point cloud goes through the same atomic write (pipeline.core.meshio)."""
    from pipeline.core.meshio import write_points

    def write(self, file_obj=None, file_type=None, **kw):
        Path(file_obj).write_bytes(b"ply\n")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(trimesh.PointCloud, "export", write)
    with pytest.raises(OSError):
        write_points(tmp_path / "p.ply", np.zeros((3, 3)))
    assert leftovers(tmp_path) == []


def test_a_mesh_is_written_whole_with_its_record(fake_run, capsys):
    for suffix in (".ply", ".gltf"):
        assert main(export("--mesh", fake_run.dir / f"m{suffix}")) == 0
    assert leftovers(fake_run.dir) == ["m.gltf", "m.gltf.json", "m.ply", "m.ply.json"]
    loaded = trimesh.load(str(fake_run.dir / "m.gltf"), force="mesh")  # buffers embedded
    record = json.loads((fake_run.dir / "m.gltf.json").read_text())
    assert len(loaded.faces) == record["n_faces"] > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mesh", "{d}/dir.ply"], "dir.ply: is a directory"),
        (["--mesh", "{d}/m.ply", "--points", "{d}/dir.ply"], "dir.ply: is a directory"),
        (["--mesh", "{d}/holder.ply"], "holder.ply.json: is a directory"),
        (["--mesh", "{d}/m.xyz"], "unknown format '.xyz' for --mesh"),
        (["--mesh", "{d}/m.ply", "--points", "{d}/p.obj"], "unknown format '.obj' for --points"),
        (["--mesh", "{d}/a_file/m.ply"], "a_file is a file, not a directory"),
        (["--mesh", "{d}/m.ply", "--points", "{d}/m.ply"], "named by both --mesh and --points"),
    ],
)
def test_an_output_that_cannot_be_written_is_refused_before_the_run_is_opened(
    fake_run, capsys, args, message
):
    """On the old code a directory gave a traceback after the whole grid was computed, and an
    unknown --points suffix was found only after the mesh was written."""
    d = fake_run.dir
    d.mkdir()
    (d / "dir.ply").mkdir()
    (d / "holder.ply.json").mkdir()
    (d / "a_file").write_text("x")
    before = leftovers(d)
    assert main(export(*(a.format(d=d) for a in args))) == 2
    err = capsys.readouterr().err
    assert err.startswith("nerflab export: error: ") and message in err, err
    assert fake_run.opened == []
    assert leftovers(d) == before


def test_an_unwritable_directory_is_refused_before_the_run_is_opened(
    fake_run, read_only_dir, capsys
):
    assert main(export("--mesh", read_only_dir / "m.ply")) == 2
    assert "not writable" in capsys.readouterr().err
    assert fake_run.opened == [] and leftovers(read_only_dir) == []


def test_a_grid_beyond_memory_is_refused_before_any_sample(fake_run, monkeypatch, capsys):
    """--resolution 100000: about 7 PiB; on the old code numpy was asked for it (here the
    stand-in grid would be sampled instead)."""
    monkeypatch.setattr(E, "sample_density", lambda *a, **k: pytest.fail("sampled"))
    assert main(export("--mesh", fake_run.dir / "m.ply", "--resolution", "100000")) == 2
    err = capsys.readouterr().err
    assert "a density grid of 100000x100000x100000 samples" in err
    assert "TiB, 8.0 GiB available" in err and "--allow-large" in err
    assert leftovers(fake_run.dir) == []


def test_the_grid_memory_estimate_refuses_only_what_cannot_fit(monkeypatch):
    """512 samples a side: about 3 GiB (the grid, its padded copy and a surface as large as the
    box's sides), refused with 2 GiB available and accepted with 8; allow_large goes ahead."""
    shape, _ = E.grid_shape(np.array(BOX.lo), np.array(BOX.hi), 512)
    assert 2.5 * GiB < E.grid_memory_bytes(shape, 1 << 18) < 3.5 * GiB
    run = SimpleNamespace(model=SimpleNamespace(box=BOX), run_dir=Path("run"))
    cfg = E.ExportConfig(resolution=512)
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 2 * GiB)
    with pytest.raises(ResourceError, match="needs about 2.8 GiB, 2.0 GiB available"):
        E.check_export(run, cfg)
    E.check_export(run, E.ExportConfig(resolution=512, allow_large=True))  # a warning only
    monkeypatch.setattr(machine, "available_memory_bytes", lambda: 8 * GiB)
    E.check_export(run, cfg)


@pytest.mark.parametrize(
    "bounds",
    ["-inf,0,0,1,1,1", "0,0,0,inf,1,1", "nan,0,0,1,1,1", "0,0,0,1,1,1e309"],
)
def test_non_finite_bounds_are_refused_by_the_parser(fake_run, capsys, bounds):
    with pytest.raises(SystemExit) as e:
        main(export("--mesh", fake_run.dir / "m.ply", f"--bounds={bounds}"))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --bounds: must be six finite numbers" in err or "X0 < X1" in err, err
    assert fake_run.opened == []


@pytest.mark.parametrize(
    "bounds",
    [
        "-1e308,-1,-1,1e308,1,1",  # an extent that overflows to inf
        "-1e5,-1,-1,1,1,1",  # 50000 box sides
        "1e6,1e6,1e6,1.000001e6,1.000001e6,1.000001e6",  # small, but far from the scene
    ],
)
def test_absurd_bounds_are_refused_before_any_sample(fake_run, monkeypatch, capsys, bounds):
    """On the old code 1e308 crashed in the grid shape (inf / nan); 1e5 asked for a grid of
    cells each 780 box sides wide."""
    monkeypatch.setattr(E, "sample_density", lambda *a, **k: pytest.fail("sampled"))
    assert main(export("--mesh", fake_run.dir / "m.ply", f"--bounds={bounds}")) == 2
    err = capsys.readouterr().err
    assert "from the centre of the run's box" in err and "at most 100 box sides" in err, err
    assert leftovers(fake_run.dir) == []


@pytest.mark.parametrize(
    "bounds, message",
    [
        (((0.0, 0.0, float("nan")), (1.0, 1.0, 1.0)), "3 finite numbers"),
        (((0.0, 0.0, 0.0), (1.0, float("inf"), 1.0)), "3 finite numbers"),
        (((0.0, 0.0, 0.0), (1.0, 0.0, 1.0)), "lo < hi"),
    ],
)
def test_the_library_refuses_the_same_bounds(bounds, message):
    run = SimpleNamespace(model=SimpleNamespace(box=BOX), run_dir=Path("run"))
    with pytest.raises(E.ExportError, match=message):
        E.export_box(run, bounds)


def test_a_resolution_no_float_can_hold_is_refused():
    with pytest.raises(E.ExportError, match="2 to 1048576 samples per side"):
        E.grid_shape(np.zeros(3), np.ones(3), 10**400)
