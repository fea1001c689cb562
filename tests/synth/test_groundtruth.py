"""Ground-truth cross-checks: what synth writes must agree with Mitsuba's own cameras
and geometry."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.core import conventions as cv
from pipeline.core import imageio
from synth.dataset import RenderConfig, make_renderer, prepare
from tests.helpers import load_transforms, pose_and_cam, unproject_z_depth_opengl


def read_ply_mesh(path):
    """Vertices and faces of a PLY written by synth.meshes.write_ply."""
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    n_v = int(next(ln.split()[-1] for ln in lines if ln.startswith("element vertex")))
    n_f = int(next(ln.split()[-1] for ln in lines if ln.startswith("element face")))
    n_props = sum(1 for ln in lines if ln.startswith("property float"))
    v = (
        np.frombuffer(body[: n_v * n_props * 4], "<f4")
        .reshape(n_v, n_props)[:, :3]
        .astype(np.float64)
    )
    f = np.frombuffer(
        body[n_v * n_props * 4 :], dtype=[("n", "u1"), ("i", "<i4", (3,))], count=n_f
    )["i"]
    return v, f.astype(np.int64)


def point_triangle_distance(p, a, b, c):
    """Exact distances from points p [n,3] to triangles (a, b, c) [n,3] (Ericson's region test)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.sum(ab * ap, -1), np.sum(ac * ap, -1)
    bp = p - b
    d3, d4 = np.sum(ab * bp, -1), np.sum(ac * bp, -1)
    cp = p - c
    d5, d6 = np.sum(ab * cp, -1), np.sum(ac * cp, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
    closest = a + v[:, None] * ab + w[:, None] * ac  # interior

    # Fall back to the nearest point on each edge when outside the triangle.
    def seg(p0, p1):
        d = p1 - p0
        t = np.clip(np.sum((p - p0) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-300), 0, 1)
        return p0 + t[:, None] * d

    outside = (va < 0) | (vb < 0) | (vc < 0) | ~np.isfinite(v) | ~np.isfinite(w)
    cands = np.stack([seg(a, b), seg(b, c), seg(c, a)])
    dist_edge = np.min(np.linalg.norm(cands - p[None], axis=-1), axis=0)
    dist_in = np.linalg.norm(closest - p, axis=-1)
    return np.where(outside, dist_edge, dist_in)


def distance_to_mesh(points, v, f, k=24, recheck=1e-4):
    """Exact point-to-mesh distance: nearest-centroid candidates, brute force where they are far."""
    centroids = v[f].mean(1)
    _, idx = cKDTree(centroids).query(points, k=k)
    best = np.full(len(points), np.inf)
    for j in range(k):
        tri = v[f[idx[:, j]]]
        best = np.minimum(best, point_triangle_distance(points, tri[:, 0], tri[:, 1], tri[:, 2]))
    tri = v[f]
    for i in np.flatnonzero(best > recheck):  # large triangles next to small ones: check them all
        p = np.broadcast_to(points[i], (len(f), 3))
        best[i] = point_triangle_distance(p, tri[:, 0], tri[:, 1], tri[:, 2]).min()
    return best


def test_transforms_rays_equal_mitsuba_sensor_rays(tmp_path):
    prepared = prepare("sphere", RenderConfig(res=24, views=3, spp=4))
    renderer = make_renderer(prepared, tmp_path)
    worst = 0.0
    for pose in prepared.poses:
        o_mi, d_mi = renderer.sensor_rays(pose)
        rays = cv.pixel_rays_opengl(pose, prepared.cam)
        worst = max(worst, np.abs(d_mi - rays.directions).max())
        # Mitsuba starts rays at the near plane: its origin lies on our ray.
        off = o_mi - rays.origins
        t = np.sum(off * rays.directions, -1, keepdims=True)
        np.testing.assert_allclose(off, t * rays.directions, atol=1e-5)
    assert worst < 1e-5, worst


def test_depth_backprojects_onto_mesh(tiny_multi):
    v, f = zip(*[read_ply_mesh(p) for p in sorted((tiny_multi / "meshes").glob("*.ply"))])
    offs = np.cumsum([0] + [len(x) for x in v[:-1]])
    verts = np.concatenate(v)
    faces = np.concatenate([ff + o for ff, o in zip(f, offs)])
    extent = np.linalg.norm(verts.max(0) - verts.min(0))
    for k in range(len(load_transforms(tiny_multi)["frames"])):
        pose, cam, fr = pose_and_cam(tiny_multi, k)
        z = np.load(tiny_multi / fr["depth_npy_path"])
        mask = imageio.read_image(tiny_multi / fr["mask_path"])[..., 0] > 0.5
        assert mask.any()
        assert np.all(z[~mask] == 0) and np.all(z[mask] > 0)
        pts = unproject_z_depth_opengl(z, pose, cam)[mask]
        d = distance_to_mesh(pts, verts, faces)
        # float32 depth: relative error ~1e-7 of the distance to the camera (measured ~3e-7 here).
        assert d.max() < 1e-5 * extent, d.max()


def test_mesh_vertices_project_inside_mask(tiny_sphere):
    v, _ = read_ply_mesh(tiny_sphere / "meshes" / "mesh_0.ply")
    for k in range(4):
        pose, cam, fr = pose_and_cam(tiny_sphere, k)
        mask = imageio.read_image(tiny_sphere / fr["mask_path"])[..., 0] > 0.5
        uv, z = cv.project_opengl(v, pose, cam)
        inside = (
            (uv[:, 0] >= 0) & (uv[:, 0] < cam.w) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.h) & (z > 0)
        )
        px = np.floor(uv[inside]).astype(int)
        # Every vertex falls in the silhouette's pixel or next to it
        # (the mask samples pixel centres).
        dilated = mask.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                dilated |= np.roll(np.roll(mask, dy, 0), dx, 1)
        assert dilated[px[:, 1], px[:, 0]].all()
        # Vertices well inside the silhouette (facing the camera, not grazing) land on covered
        # pixels.
        n = v[inside] / np.linalg.norm(
            v[inside], axis=1, keepdims=True
        )  # unit sphere: normal = position
        to_cam = pose[:3, 3] - v[inside]
        facing = np.sum(n * to_cam, 1) / np.linalg.norm(to_cam, axis=1) > 0.3
        assert facing.sum() > 100
        assert mask[px[facing, 1], px[facing, 0]].all()


def test_multiview_consistency(tiny_multi):
    """A point back-projected from view A reprojects into view B where B's depth agrees
    (when visible).

    For every surface point seen by A, B's depth at the four pixel centres around its projection
    must include a surface at or in front of it (within the pixel footprint): either B sees the same
    surface there, or something occludes it. B seeing only background, or only surfaces behind the
    point, would contradict A.
    """
    t = load_transforms(tiny_multi)
    n_agree = n_total = 0
    for a in range(len(t["frames"])):
        pose_a, cam, fa = pose_and_cam(tiny_multi, a)
        za = np.load(tiny_multi / fa["depth_npy_path"])
        pts = unproject_z_depth_opengl(za, pose_a, cam)[za > 0]
        for b in range(len(t["frames"])):
            if a == b:
                continue
            pose_b, _, fb = pose_and_cam(tiny_multi, b)
            zb = np.load(tiny_multi / fb["depth_npy_path"])
            uv, z = cv.project_opengl(pts, pose_b, cam)
            base = np.floor(uv - 0.5).astype(int)  # top-left of the 4 surrounding pixel centres
            ok = (
                (base[:, 0] >= 0)
                & (base[:, 0] < cam.w - 1)
                & (base[:, 1] >= 0)
                & (base[:, 1] < cam.h - 1)
                & (z > 0)
            )
            zs = np.stack(
                [zb[base[ok, 1] + dy, base[ok, 0] + dx] for dy in (0, 1) for dx in (0, 1)], 1
            )
            tol = 0.05 * z[ok, None]
            consistent = np.any((zs > 0) & (zs <= z[ok, None] + tol), axis=1)
            assert consistent.mean() > 0.99, (a, b, consistent.mean())
            visible = np.any(np.abs(zs - z[ok, None]) < tol, axis=1)
            n_agree += visible.sum()
            n_total += ok.sum()
    assert n_agree > 0.2 * n_total  # the check is not vacuous: many points are seen by both views


def test_png_equals_srgb_of_exr(tiny_sphere):
    t = load_transforms(tiny_sphere)
    for fr in t["frames"][:3]:
        exr = imageio.read_exr(tiny_sphere / fr["exr_file_path"])
        rgba = np.stack([exr[c] for c in "RGBA"], -1)
        png = imageio.read_image(tiny_sphere / fr["file_path"])
        straight = imageio.straight_from_premultiplied(rgba)
        expect = imageio.srgb_from_linear(straight[..., :3])
        covered = (
            rgba[..., 3] > 0.05
        )  # straight colour of nearly transparent pixels is ill-conditioned
        assert np.abs(png[..., :3][covered] - expect[covered]).max() <= 0.5 / 255 + 1e-6
        assert np.abs(png[..., 3] - rgba[..., 3]).max() <= 0.5 / 255 + 1e-6
        white = imageio.read_image(tiny_sphere / fr["white_file_path"])
        expect_w = imageio.srgb_from_linear(imageio.composite_over(rgba, 1.0))
        assert np.abs(white[..., :3] - expect_w).max() <= 0.5 / 255 + 1e-6
        np.testing.assert_array_equal(exr["Z"], np.load(tiny_sphere / fr["depth_npy_path"]))


def test_sphere_depth_matches_closed_form(tiny_sphere):
    """The unit sphere seen from distance r:
    depth at the centre pixel ray is r - 1 (to tessellation)."""
    pose, cam, fr = pose_and_cam(tiny_sphere, 0)
    z = np.load(tiny_sphere / fr["depth_npy_path"])
    rays = cv.pixel_rays_opengl(pose, cam)
    o, d = rays.origins, rays.directions
    b = np.sum(o * d, -1)
    disc = b * b - (np.sum(o * o, -1) - 1.0)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0))
    z_true = t * np.sum(d * -pose[:3, 2], -1)
    mask = z > 0
    both = mask & hit & (disc > 0.05)  # away from grazing silhouettes
    assert np.abs(z[both] - z_true[both]).max() < 2e-3
    assert (mask == hit).mean() > 0.97


def test_normals_are_unit_and_face_the_camera(tiny_sphere):
    pose, cam, fr = pose_and_cam(tiny_sphere, 1)
    exr = imageio.read_exr(tiny_sphere / fr["exr_file_path"])
    n = np.stack([exr["N.X"], exr["N.Y"], exr["N.Z"]], -1)
    mask = exr["Z"] > 0
    np.testing.assert_allclose(np.linalg.norm(n[mask], axis=-1), 1.0, atol=1e-3)
    rays = cv.pixel_rays_opengl(pose, cam)
    assert (np.sum(n[mask] * rays.directions[mask], -1) < 0.05).all()


def test_transforms_json_contract(tiny_sphere):
    t = load_transforms(tiny_sphere)
    keys = "camera_model fl_x fl_y cx cy w h frames train_filenames val_filenames test_filenames"
    assert set(keys.split()) <= set(t)
    assert t["camera_model"] == "PINHOLE"
    tr, va, te = (set(t[k]) for k in ("train_filenames", "val_filenames", "test_filenames"))
    assert not (tr & te) and not (tr & va) and not (va & te)
    assert tr | va | te == {f["file_path"] for f in t["frames"]}
    for f in t["frames"]:
        for key in (
            "file_path",
            "depth_file_path",
            "depth_npy_path",
            "mask_path",
            "exr_file_path",
            "white_file_path",
        ):
            assert (tiny_sphere / f[key]).is_file(), (key, f[key])
        m = np.array(f["transform_matrix"])
        assert m.shape == (4, 4) and np.array_equal(m[3], [0, 0, 0, 1])
        np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-9)


def test_depth_png_holds_the_exact_depth_to_half_a_unit(tiny_sphere):
    """depth_file_path is a 16-bit PNG in depth_unit_scale_factor units (mm here),
    what nerfstudio reads."""
    from pipeline.core.depthio import read_depth

    t = load_transforms(tiny_sphere)
    unit = t["depth_unit_scale_factor"]
    assert unit == 1e-3
    for f in t["frames"]:
        assert f["depth_file_path"].endswith(".png") and f["depth_npy_path"].endswith(".npy")
        exact = np.load(tiny_sphere / f["depth_npy_path"])
        png = read_depth(tiny_sphere / f["depth_file_path"], unit)
        assert np.array_equal(png > 0, exact > 0)
        assert np.abs(png - exact).max() <= unit / 2 + 1e-6
