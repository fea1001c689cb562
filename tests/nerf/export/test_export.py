"""Geometry export (nerf.export.mesh, nerf.export.visibility): an analytic density sphere, the auto
level, components, the median depth through the grid, what the cameras see, point clouds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.export import mesh as E
from nerf.export import visibility as V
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
    assert len(np.unique(V.component_labels(len(mesh.vertices), mesh.faces))) == 2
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


# --------------------------------------------------------------------------------------------
# What the training cameras see


def march_reference(sigma, lo, h, o, d):
    """Eq. (1) of nerf.export.visibility in float64, straight from its definition: every step of
    ``h`` from where the ray enters the grid to where it leaves, no block skipped, no segments."""
    from scipy.ndimage import map_coordinates

    top = lo + h * (np.array(sigma.shape) - 1)
    t_in, t_out = V.ray_box(o[None], d[None], lo, top)
    if not t_out[0] > t_in[0]:
        return math.inf, 0.0
    n = int(math.ceil((t_out[0] - t_in[0]) / h))
    t_mid = t_in[0] + h * (np.arange(n) + 0.5)
    u = ((o + t_mid[:, None] * d) - lo) / h  # [n, 3]
    tau = np.cumsum(map_coordinates(sigma.astype(np.float64), u.T, order=1, cval=0.0) * h)
    opacity = 1 - math.exp(-tau[-1])
    if tau[-1] < math.log(2):
        return math.inf, opacity
    j = int(np.argmax(tau >= math.log(2)))
    before = tau[j - 1] if j else 0.0
    t = t_in[0] + h * (j + (math.log(2) - before) / (tau[j] - before))
    return t, 1 - math.exp(-tau[j])


def test_the_median_depth_of_a_step_is_where_the_optical_depth_reaches_ln2():
    """Samples 0 for x < x_5, S from x_5 on: trilinear, the density ramps over [x_4, x_5] (optical
    depth S h / 2 = 0.25 across it) and is S after, so along +x the depth ln 2 is reached at
    x_5 + (ln 2 - 0.25) / S; a ray that misses the grid never stops; a thin slab of optical depth
    0.2 lets it through with opacity 1 - exp(-0.2)."""
    h, lo = 0.1, np.array([0.0, 0.0, 0.0])
    sigma = np.zeros((20, 5, 5), np.float32)
    sigma[5:] = S = 0.5 / h
    g = V.march_grid(sigma, lo, h, empty=0.0)
    o = np.array([[-1.0, 0.2, 0.2], [-1.0, 0.25, 0.33], [-1.0, 3.0, 0.2], [0.7, 0.2, 0.2]])
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    out = V.median_depth(g, o, d)
    x_half = 0.5 + (math.log(2) - 0.25) / S
    np.testing.assert_allclose(out.ray_t[:2], x_half + 1.0, rtol=1e-6)
    assert out.ray_t[2] == math.inf and out.opacity[2] == 0.0
    np.testing.assert_allclose(out.ray_t[3], (math.log(2) / S) + 0.0, rtol=1e-6)  # starts inside
    assert (out.opacity[[0, 1, 3]] >= 0.5).all()
    thin = np.zeros((20, 5, 5), np.float32)
    thin[8:10] = 1.0  # ramp up over [x_7, x_8], flat to x_9, down over [x_9, x_10]: 2 h
    out = V.median_depth(V.march_grid(thin, lo, h, 0.0), o[:1], d[:1])
    assert out.ray_t[0] == math.inf and out.opacity[0] == pytest.approx(1 - math.exp(-0.2))


@pytest.mark.parametrize("segment", [3, 32])
def test_the_median_depth_march_equals_its_plain_float64_twin(segment):
    """Blobs of density in an empty grid, rays from everywhere around: block skipping and segments
    change nothing."""
    rng = np.random.default_rng(1)
    n, h, lo = 24, 0.05, np.array([-0.6, -0.6, -0.6])
    x = lo + h * np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1)
    sigma = np.zeros((n, n, n))
    for c, r, s in [((0.1, 0.0, 0.1), 0.25, 40.0), ((-0.3, 0.3, -0.2), 0.1, 8.0)]:
        sigma += s * np.clip(1 - np.linalg.norm(x - c, axis=-1) / r, 0, None)
    o = rng.normal(size=(200, 3)) * 1.5
    o[:5] = rng.uniform(-0.5, 0.5, size=(5, 3))  # inside the grid
    d = rng.normal(size=(200, 3)) * 0.3 - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    out = V.median_depth(V.march_grid(sigma, lo, h, 0.0), o, d, chunk=64, segment=segment)
    ref = np.array([march_reference(sigma, lo, h, o[i], d[i]) for i in range(len(o))])
    hit = np.isfinite(ref[:, 0])
    assert 20 < hit.sum() < 190  # both kinds of ray
    np.testing.assert_array_equal(np.isfinite(out.ray_t), hit)
    np.testing.assert_allclose(out.ray_t[hit], ref[hit, 0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.opacity, ref[:, 1], atol=1e-5)


def ring_of_cameras(n: int = 8, distance: float = 3.0, px: int = 32):
    """``n`` cameras around the origin at two heights, looking at it (40 degrees across)."""
    from pipeline.core.conventions import Pinhole, look_at_opengl

    cam = Pinhole.from_fov_x(px, px, 40.0)
    out = []
    for i in range(n):
        a, z = 2 * math.pi * i / n, (0.8 if i % 2 else -0.6)
        eye = distance * np.array([math.cos(a), math.sin(a), z]) / math.hypot(1.0, z)
        out.append(E.Camera(look_at_opengl(eye, (0.0, 0.0, 0.0)), cam))
    return out


def shell_density(inner: float, outer: float, level: float, width: float = 0.05):
    """Dense between the radii, crossing ``level`` at both: a closed ball with a hollow inside."""

    def f(x: torch.Tensor) -> torch.Tensor:
        r = x.norm(dim=-1)
        return level * torch.exp(torch.minimum(outer - r, r - inner) / width)

    return f


def test_the_inside_of_a_closed_object_no_camera_sees_is_dropped():
    """A ball with a hollow: marching cubes finds the outer sphere and the hollow's wall inside it;
    every camera's median depth stops at the outer one, so the inner wall goes (and is recorded as
    dropped), the outer sphere stays whole."""
    res = 48
    _, h = E.grid_shape(np.array(BOX.lo), np.array(BOX.hi), res)
    level = E.auto_level(h)
    grid = E.sample_density(
        shell_density(0.3, 0.6, level), BOX, np.array(BOX.lo), np.array(BOX.hi), res
    )
    every = E.extract_surface(grid, level)
    inner = np.linalg.norm(every.vertices, axis=1) < 0.45
    assert inner.any() and (~inner).any()
    mesh, info = E.surface_from_grid(grid, ring_of_cameras(), E.ExportConfig())
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - 0.6).max() < h
    assert info["unseen"]["faces_dropped"] >= inner[every.faces].all(1).sum()
    assert len(mesh.faces) >= 0.95 * (~inner[every.faces]).all(1).sum()  # the outer sphere
    assert "not seen" in info["unseen"]["why"]
    kept_all, info_all = E.surface_from_grid(grid, None, E.ExportConfig(keep="all", largest=0))
    assert len(kept_all.faces) == len(every.faces) and "unseen" not in info_all


def test_a_floater_away_from_the_surface_is_dropped_and_a_piece_beside_it_kept():
    """A sphere of radius 0.6, a speck (radius 0.05, 0.7 % of the area) far out in a corner and
    another speck 3 cells off the sphere: the automatic rule keeps the largest groups that hold 99 %
    of the area, with pieces within 8 cells merged, so only the far speck goes."""
    res = 96
    _, h = E.grid_shape(np.array(BOX.lo), np.array(BOX.hi), res)
    level = E.auto_level(h)
    parts = [
        sphere_density(0.6, level, width=0.02),
        sphere_density(0.05, level, width=0.02, centre=(0.8, 0.8, 0.8)),
        sphere_density(0.05, level, width=0.02, centre=(0.6 + 0.05 + 3 * h, 0.0, 0.0)),
    ]
    grid = E.sample_density(
        lambda x: sum(p(x) for p in parts), BOX, np.array(BOX.lo), np.array(BOX.hi), res
    )
    every = E.extract_surface(grid, level)
    assert len(np.unique(V.component_labels(len(every.vertices), every.faces))) == 3
    mesh, info = E.surface_from_grid(grid, None, E.ExportConfig(keep="all"))
    far = np.linalg.norm(mesh.vertices - 0.8, axis=1) < 0.1
    near = np.linalg.norm(mesh.vertices - [0.6 + 0.05 + 3 * h, 0, 0], axis=1) < 0.06 + h
    assert not far.any() and near.any()
    g = info["small_groups"]
    assert (g["groups"], g["kept"]) == (2, 1) and 0.003 < g["area_dropped"] < 0.01
    assert g["faces_dropped"] == len(every.faces) - len(mesh.faces)
    whole, _ = E.surface_from_grid(grid, None, E.ExportConfig(keep="all", largest=0))
    assert len(whole.faces) == len(every.faces)


def test_a_view_sees_the_points_on_its_depth_and_not_those_behind_or_on_a_transparent_pixel():
    """A camera at y = -3 looking along +y (image right = +x) whose left half shows a surface at
    z-depth 2 (the plane y = -1)."""
    from pipeline.core.conventions import Pinhole, look_at_opengl, pixel_directions_opengl

    cam = Pinhole(20.0, 20.0, 8.0, 8.0, 16, 16)
    pose = look_at_opengl((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))
    opacity = np.zeros((16, 16))
    opacity[:, :8] = 1.0
    ray_t = 2.0 * np.linalg.norm(pixel_directions_opengl(cam), axis=-1)  # z-depth 2 everywhere
    view = V.DepthView(pose, cam, ray_t, opacity)
    pts = np.array(
        [
            [-0.3, -1.0, 0.1],  # left, on the surface
            [-0.3, -0.95, 0.1],  # left, 0.05 behind it
            [-0.3, -0.5, 0.1],  # left, 0.5 behind it
            [0.3, -1.0, 0.1],  # right: a transparent pixel
            [-0.3, -4.0, 0.1],  # behind the camera
        ]
    )
    idx, _ = V.seen_in_view(pts, view, tolerance=0.1)
    assert idx.tolist() == [0, 1]
    np.testing.assert_array_equal(V.seen_counts(pts, [view, view], 0.01), [2, 0, 0, 0, 0])
