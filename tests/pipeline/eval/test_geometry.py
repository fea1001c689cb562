"""Geometry in the eval stage (pipeline.eval.geometry), the export CLI,
the bench and the batch table."""

from __future__ import annotations

import json

import numpy as np
import pytest

import pipeline.eval.geometry as G
from nerf.export.mesh import ExportConfig, SurfaceMesh, density_grid
from nerf.inference import open_run
from pipeline.benchmarks import regression as bench
from pipeline.commands.main import main
from pipeline.core import geometry_metrics as gm
from pipeline.core.meshio import read_mesh, read_points
from pipeline.core.sim3 import Sim3
from pipeline.eval.evaluation import run_eval
from tests.helpers import random_rotation


def exporting(mesh: gm.Mesh, configs: list | None = None):
    """A stand-in for :func:`nerf.export.mesh.export_mesh` that returns ``mesh``
    (the model's frame), keeping the configurations it was asked for in ``configs``."""

    def fake(run, cfg, progress=None, grid=None):
        if configs is not None:
            configs.append(cfg)
        return SurfaceMesh(mesh.vertices, mesh.faces, np.zeros_like(mesh.vertices), None), {
            "resolution": cfg.resolution
        }

    return fake


def test_the_true_mesh_as_prediction_scores_perfectly_and_is_reported(
    tiny_run, tiny_sphere, tmp_path, monkeypatch
):
    truth = read_mesh(tiny_sphere / "meshes" / "mesh_0.ply")
    monkeypatch.setattr(G, "export_mesh", exporting(truth))
    m = run_eval(tiny_run, tmp_path / "eval")
    s = m["summary"]
    # 0 up to the candidate search's bound (a sample on a long thin pole triangle of the UV sphere
    # may be measured to its neighbour: pipeline.core.geometry_metrics.distance_to_mesh)
    assert (
        s["chamfer_l1"] == pytest.approx(0.0, abs=1e-5)
        and s["fscore_1pct"] == 1.0
        and s["fscore_05pct"] == 1.0
    )
    assert s["normal_consistency"] == pytest.approx(1.0, abs=1e-3)
    g = json.loads((tmp_path / "eval" / "metrics.json").read_text())["geometry"]
    assert g["mapped_by_sim3"] is False and g["diagonal"] == pytest.approx(
        2 * np.sqrt(3), rel=0.02
    )  # unit sphere
    assert 0.4 < g["truth_seen_fraction"] < 1.0  # a hemisphere rig does not see the underside
    assert (tmp_path / "eval" / "geometry.png").is_file() and len(
        read_mesh(tmp_path / "eval" / "mesh.ply").faces
    )
    page = (tmp_path / "eval" / "index.html").read_text()
    assert "<h2>Geometry</h2>" in page and "geometry.png" in page and "Chamfer-L1" in page
    assert not any(u["what"] == "geometry" for u in m["not_scored"])


def test_the_eval_scores_the_whole_file_the_export_command_writes(
    tiny_run, tiny_sphere, tmp_path, monkeypatch
):
    """The eval exports with the configuration ``nerflab export --mesh OUT --resolution R --colour
    none`` asks for, and scores all of it: a sphere hidden inside the true one (what no camera
    sees, left out of the accuracy before) counts, at its distance from the truth."""
    from pipeline.commands import export as export_command
    from pipeline.commands.main import build_parser

    truth = read_mesh(tiny_sphere / "meshes" / "mesh_0.ply")
    inner = gm.Mesh(0.3 * truth.vertices, truth.faces)  # radius 0.3: 0.7 from the truth
    configs = []
    monkeypatch.setattr(G, "export_mesh", exporting(gm.concatenate([truth, inner]), configs))
    m = run_eval(tiny_run, tmp_path / "eval", geometry=G.GeometryConfig(resolution=40))
    a = build_parser().parse_args(
        ["export", str(tiny_run), "--mesh", "x.ply", "--resolution", "40", "--colour", "none"]
    )
    assert configs == [export_command.config_from_args(a)]
    g = json.loads((tmp_path / "eval" / "metrics.json").read_text())["geometry"]
    share = 0.3**2 / (1 + 0.3**2)  # the inner sphere's share of the area
    assert g["prediction_hidden_fraction"] > share  # with the underside the rig never sees
    assert m["summary"]["accuracy_mean"] == pytest.approx(share * 0.7, rel=0.05)
    assert g["scores"]["precision_1pct"] == pytest.approx(1 - share, abs=0.01)
    scored = read_mesh(tmp_path / "eval" / "mesh.ply")
    assert len(scored.faces) == g["n_faces_scored"] == 2 * len(truth.faces)


def test_a_run_on_recovered_poses_is_mapped_through_the_sim3(tiny_sphere, tmp_path):
    """The prediction lies in the reconstruction's frame (the truth mapped by recon_from_true);
    mapped back by the pose stage's sim3_true_from_recon it coincides with the truth: a wrong map
    would be far off."""
    rng = np.random.default_rng(2)
    recon_from_true = Sim3(0.29, random_rotation(rng), rng.normal(size=3))
    pose_dir = tmp_path / "pose"
    pose_dir.mkdir()
    (pose_dir / "meta.json").write_text(
        json.dumps(
            {
                "stage": "pose",
                "input": str(tiny_sphere),
                "sim3_true_from_recon": recon_from_true.inverse().to_dict(),
            }
        )
    )
    truth = read_mesh(tiny_sphere / "meshes" / "mesh_0.ply")
    found = G.find_truth({"data_dir": str(pose_dir)}, {"synth": {"data_dir": str(tiny_sphere)}})
    assert found.pose_dir == pose_dir and found.synth_dir == tiny_sphere
    in_recon = gm.transform(truth, recon_from_true)
    back = gm.transform(in_recon, found.true_from_model)
    np.testing.assert_allclose(back.vertices, truth.vertices, atol=1e-9)
    assert gm.chamfer_l1(back, truth, n=2000) == pytest.approx(
        0.0, abs=1e-5
    )  # the search bound, as above
    assert gm.chamfer_l1(in_recon, truth, n=2000) > 0.1


@pytest.mark.parametrize(
    "meta, stages, why",
    [
        (
            {"data_dir": "/nonexistent"},
            {},
            "no synth lineage",
        ),  # a user's capture, Blender-layout data
        (
            {"data_dir": "/nonexistent"},
            {"synth": {"data_dir": "/nonexistent"}},
            "not a synth dataset",
        ),
    ],
)
def test_data_without_true_meshes_is_not_scored_with_the_reason(meta, stages, why):
    with pytest.raises(G.NotScored, match=why):
        G.find_truth(meta, stages)


def test_missing_meshes_and_a_missing_sim3_are_not_scored(tiny_sphere, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny_sphere, ds)
    pose_dir = tmp_path / "pose"
    pose_dir.mkdir()
    (pose_dir / "meta.json").write_text(json.dumps({"stage": "pose"}))
    with pytest.raises(G.NotScored, match="no Sim"):
        G.find_truth({"data_dir": str(pose_dir)}, {"synth": {"data_dir": str(ds)}})
    shutil.rmtree(ds / "meshes")
    with pytest.raises(G.NotScored, match="missing"):
        G.find_truth({"data_dir": str(ds)}, {"synth": {"data_dir": str(ds)}})


def test_eval_records_why_geometry_was_not_scored(tiny_run, tmp_path):
    from pipeline.eval.geometry import GeometryConfig

    m = run_eval(tiny_run, tmp_path / "eval", geometry=GeometryConfig(resolution=0))
    assert m["geometry"] == {"not_scored": "geometry scoring was turned off"}
    assert {"what": "geometry", "why": "geometry scoring was turned off"} in m["not_scored"]
    assert m["summary"]["chamfer_l1"] is None
    assert "Not scored" in (tmp_path / "eval" / "index.html").read_text()


def test_export_cli_writes_a_mesh_and_a_point_cloud(tiny_run, tmp_path, capsys):
    grid = density_grid(open_run(tiny_run), ExportConfig(resolution=24))
    level = float(np.median(grid.sigma[grid.sigma > 0]))  # a level the tiny field surely crosses
    for name, colour in (("mesh.ply", "normal"), ("mesh.obj", "none"), ("mesh.glb", "views")):
        assert (
            main(
                [
                    "export",
                    str(tiny_run),
                    "--mesh",
                    str(tmp_path / name),
                    "--resolution",
                    "24",
                    "--level",
                    str(level),
                    "--colour",
                    colour,
                    "--largest",
                    "2",
                    "-q",
                ]
            )
            == 0
        )
        assert len(read_mesh(tmp_path / name).faces) > 0
        record = json.loads((tmp_path / f"{name}.json").read_text())
        assert record["n_faces"] == len(read_mesh(tmp_path / name).faces)
        assert {"unseen", "small_groups"} <= set(record["dropped"])
        assert "why" in record["dropped"]["unseen"]
    out = capsys.readouterr().out
    assert "level" in out and "seen by no training view" in out
    args = ["export", str(tiny_run), "--mesh", str(tmp_path / "all.ply"), "--resolution", "24"]
    assert main(args + ["--level", str(level), "--keep-hidden", "--largest", "0", "-q"]) == 0
    record = json.loads((tmp_path / "all.ply.json").read_text())
    assert record["n_faces"] == record["dropped"]["marching_cubes_faces"]
    assert "unseen" not in record["dropped"]
    assert main(["export", str(tiny_run), "--points", str(tmp_path / "points.ply"), "-q"]) in (0, 2)
    out = capsys.readouterr()
    if (tmp_path / "points.ply").exists():
        assert len(read_points(tmp_path / "points.ply")) > 0
    else:
        assert "no training pixel" in out.err
    assert (
        main(
            [
                "export",
                str(tiny_run),
                "--mesh",
                str(tmp_path / "x.ply"),
                "--resolution",
                "16",
                "--level",
                "1e30",
                "-q",
            ]
        )
        == 2
    )
    assert "never crosses" in capsys.readouterr().err
    assert main(["export", str(tiny_run)]) == 2  # nothing asked for


@pytest.mark.parametrize(
    "changes, metric, verdict",
    [
        ({"chamfer_l1": 0.02 * 1.14}, "chamfer_l1", "ok"),  # relative, 15 % floor
        ({"chamfer_l1": 0.02 * 1.2}, "chamfer_l1", "REGRESSION"),
        ({"fscore_1pct": 0.6 - 0.02}, "fscore_1pct", "ok"),
        ({"fscore_1pct": 0.6 - 0.05}, "fscore_1pct", "REGRESSION"),
        ({"fscore_1pct": 0.9}, "fscore_1pct", "ok"),
    ],
)
def test_geometry_regressions_fail_the_bench(changes, metric, verdict):
    case = {"psnr": 28.0, "chamfer_l1": 0.02, "fscore_1pct": 0.6}
    base = {"cases": {"default": case}, "tolerance": {"default": {}}, "reference_s": [0.2]}
    cur = {"reference_s": 1.0, "reference_s_after": 1.0, "cases": {"default": {**case, **changes}}}
    lines, failed = bench.compare(cur, base)
    row = next(line for line in lines if line.split()[1:2] == [metric])
    assert row.split()[-1] == verdict and failed == (verdict == "REGRESSION")


def test_the_geometry_table_puts_psnr_beside_chamfer(tmp_path):
    for run, geo in (
        ("a/eval-fast-colmap", {"scores": {"chamfer_l1": 0.01, "fscore_1pct": 0.8}}),
        ("b/eval-fast-colmap", {"not_scored": "no true meshes"}),
    ):
        (tmp_path / run).mkdir(parents=True)
        (tmp_path / run / "metrics.json").write_text(
            json.dumps({"summary": {"psnr": 30.0}, "preset": "fast", "stages": {}, "geometry": geo})
        )
    rows = G.write_geometry_table(tmp_path)
    assert [(r["run"], r["psnr"], r["chamfer_l1"], r["geometry_note"]) for r in rows] == [
        ("a", 30.0, 0.01, ""),
        ("b", 30.0, None, "no true meshes"),
    ]
    assert "chamfer_l1" in (tmp_path / "geometry.md").read_text()
