"""Geometry export (nerf.export.mesh): an analytic density sphere, the auto level, components,
point clouds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.export import mesh as E
from nerf.types import SceneBox

BOX = SceneBox((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def sphere_density(radius: float, level: float, width: float = 0.05, centre=(0.0, 0.0, 0.0)):
    """``sigma(x) = level * exp((radius - |x - centre|) / width)``:
    it crosses ``level`` exactly at the radius."""
    c = torch.tensor(centre)

    def f(x: torch.Tensor) -> torch.Tensor:
        return level * torch.exp((radius - (x - c).norm(dim=-1)) / width)

    return f


def test_auto_level_is_half_opacity_across_one_cell():
    h = 0.0123
    assert 1 - math.exp(-E.auto_level(h) * h) == pytest.approx(0.5, rel=1e-12)
    with pytest.raises(E.ExportError, match="positive"):
        E.auto_level(0.0)


def test_grid_shape_keeps_cubic_cells():
    shape, h = E.grid_shape(np.array([0.0, 0, 0]), np.array([2.0, 1.0, 0.5]), 101)
    assert h == pytest.approx(0.02) and shape == (101, 51, 26)


@pytest.mark.parametrize("resolution, radius", [(48, 0.6), (64, 0.5)])
def test_a_density_sphere_exports_to_a_mesh_within_half_a_cell_of_its_radius(resolution, radius):
    _, h = E.grid_shape(np.array(BOX.lo), np.array(BOX.hi), resolution)
    level = E.auto_level(h)
    grid = E.sample_density(
        sphere_density(radius, level),
        BOX,
        np.array(BOX.lo),
        np.array(BOX.hi),
        resolution,
        chunk=5000,
    )
    mesh = E.extract_surface(grid, level)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - radius).max() < 0.5 * h
    radial = mesh.vertices / r[:, None]
    assert (mesh.normals * radial).sum(1).min() > 0.9  # normals point out
    tri = mesh.vertices[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert ((face_n * tri.mean(1)).sum(1) > 0).all()  # faces counter-clockwise seen from outside
    # closed: every edge is shared by exactly two faces
    e = np.sort(
        np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), 1
    )
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()


def test_world_density_is_the_normalised_one_over_the_box_scale():
    """A box of side 4 (scale 2): a constant normalised density 3 is a world density 1.5."""
    box = SceneBox((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    grid = E.sample_density(
        lambda x: torch.full((len(x),), 3.0), box, np.array(box.lo), np.array(box.hi), 5
    )
    np.testing.assert_allclose(grid.sigma, 1.5)
    assert grid.spacing == pytest.approx(1.0)


def test_a_level_the_density_never_reaches_is_refused():
    grid = E.sample_density(sphere_density(0.5, 1.0), BOX, np.array(BOX.lo), np.array(BOX.hi), 16)
    with pytest.raises(E.ExportError, match="never crosses"):
        E.extract_surface(grid, 1e9)


def test_keep_largest_drops_the_small_floater():
    _, h = E.grid_shape(np.array(BOX.lo), np.array(BOX.hi), 48)
    level = E.auto_level(h)
    big, small = (
        sphere_density(0.4, level, centre=(-0.3, 0, 0)),
        sphere_density(0.15, level, centre=(0.7, 0.6, 0.6)),
    )
    grid = E.sample_density(
        lambda x: big(x) + small(x), BOX, np.array(BOX.lo), np.array(BOX.hi), 48
    )
    mesh = E.extract_surface(grid, level)
    assert len(np.unique(E.component_labels(len(mesh.vertices), mesh.faces))) == 2
    kept = E.keep_largest(mesh, 1)
    assert np.linalg.norm(kept.vertices - [-0.3, 0, 0], axis=1).max() < 0.4 + h
    assert kept.faces.max() == len(kept.vertices) - 1 and len(kept.normals) == len(kept.vertices)
    assert E.keep_largest(mesh, 0) is mesh


def test_points_of_a_view_lie_at_the_expected_depth():
    from pipeline.core.conventions import Pinhole, look_at_opengl

    cam = Pinhole(20.0, 20.0, 8.0, 8.0, 16, 16)
    pose = look_at_opengl((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    opacity = np.zeros((16, 16))
    opacity[4:12, 4:12] = 1.0
    ray_t = np.full((16, 16), 2.5)
    image = np.random.default_rng(0).random((16, 16, 3))
    pc = E.points_of_view(E.RenderedView(image, pose, cam, opacity, ray_t))
    assert len(pc.points) == 64
    np.testing.assert_allclose(np.linalg.norm(pc.points - [0, 0, 3.0], axis=1), 2.5, rtol=1e-9)
    np.testing.assert_allclose(pc.colours, image[4:12, 4:12].reshape(-1, 3))


@pytest.mark.parametrize(
    "preset, contraction", [("paper-small", "off"), ("fast", "off"), ("fast", "on")]
)
def test_both_models_export_their_rendering_density_and_colours(preset, contraction):
    """A freshly initialised model of each kind: the grid holds the density its renderer uses (the
    hash grid's times its occupancy grid; a contracted model's at the contracted coordinates), and
    the colours along the normals are colours."""
    from nerf import config as C
    from nerf.components.contraction import grid_coords
    from nerf.models.registry import make_model

    cfg = C.get_preset(preset)
    if preset == "fast":
        cfg = C.replace(
            cfg,
            field={"levels": 4, "log2_table_size": 10, "finest_resolution": 32},
            sampling={"occupancy_resolution": 8, "contraction": contraction},
        )
    box = SceneBox((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    torch.manual_seed(0)
    model = make_model(cfg, box, (1.0, 1.0, 1.0)).eval()
    density = model.density_fn()
    x = torch.rand(500, 3) * 2 - 1
    with torch.no_grad():
        if preset == "fast":
            model.grid.occupied[: model.grid.occupied.numel() // 2] = False
            g = grid_coords(x) if contraction == "on" else x
            occ = model.grid.query(g)
            assert 0 < occ.sum() < len(x)
            np.testing.assert_allclose(density(x)[~occ].numpy(), 0.0)
            np.testing.assert_allclose(
                density(x)[occ].numpy(), model.field.density(g[occ]).numpy(), rtol=1e-6
            )
        else:
            np.testing.assert_allclose(
                density(x).numpy(),
                model.fine(x, torch.randn(500, 3)).sigma[:, 0].numpy(),
                rtol=1e-5,
            )  # the direction does not change the density
    grid = E.sample_density(density, box, np.array(box.lo), np.array(box.hi), 6)
    assert (
        grid.sigma.shape == (6, 6, 6) and np.isfinite(grid.sigma).all() and (grid.sigma >= 0).all()
    )
    v = np.random.default_rng(0).normal(size=(7, 3)) * 0.5
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    cols = E.colours_along_normals(model, v, n, 0.1, chunk=64)  # several chunks of vertices
    assert cols.shape == (7, 3) and (cols >= 0).all() and (cols <= 1).all()


def test_colours_along_normals_are_the_colour_of_the_surface_seen():
    """A sphere whose colour is red for x > 0 and blue elsewhere, with a green fog outside it far
    too thin to matter: each vertex gets the colour of its side."""
    from types import SimpleNamespace

    from nerf.fields.mlp import FieldOutput

    def field(x, d):
        inside = x.norm(dim=-1) < 0.5
        rgb = torch.where(
            inside[:, None],
            torch.where(x[:, :1] > 0, torch.tensor([1.0, 0, 0]), torch.tensor([0, 0, 1.0])),
            torch.tensor([0, 1.0, 0]),
        )
        return FieldOutput(rgb, torch.where(inside, 1e4, 1e-3)[:, None])

    model = SimpleNamespace(
        colour_field=lambda: field, background=torch.ones(3), box=BOX
    )  # the interface colours_along_normals uses (nerf.models.base.RadianceModel)
    v = np.array([[0.5, 0, 0], [-0.5, 0, 0], [0, 0.5, 0.01]])
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    cols = E.colours_along_normals(model, v, n, 0.05)
    np.testing.assert_allclose(cols[:2], [[1, 0, 0], [0, 0, 1]], atol=1e-3)
    assert cols[2, 2] > 0.99  # x = 0: the blue side
