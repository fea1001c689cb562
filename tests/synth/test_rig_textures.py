import numpy as np
import pytest

from synth import meshes as geometry
from synth.rig import camera_poses, split_views
from synth.scene import CameraSpec, MeshSpec, SplitSpec
from synth.textures import dead_leaves, sky_envmap


@pytest.mark.parametrize("rig", ["sphere", "hemisphere", "orbit", "spiral"])
@pytest.mark.parametrize("sampling", ["fibonacci", "stratified"])
def test_rigs_look_at_target_at_radius(rig, sampling):
    spec = CameraSpec(rig=rig, sampling=sampling, radius=2.5, target=(0.1, -0.2, 0.3))
    poses = camera_poses(spec, 30, seed=3)
    eyes = poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(eyes - spec.target, axis=1), 2.5, rtol=1e-12)
    fwd = -poses[:, :3, 2]
    to_target = (np.array(spec.target) - eyes) / 2.5
    np.testing.assert_allclose(fwd, to_target, atol=1e-12)
    for m in poses:
        np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    if rig == "hemisphere":
        assert (eyes[:, 2] - spec.target[2] > 0).all()
    if rig == "sphere":
        assert (eyes[:, 2] < spec.target[2]).any() and (eyes[:, 2] > spec.target[2]).any()


def test_fibonacci_sphere_is_even():
    eyes = camera_poses(CameraSpec(rig="sphere"), 200)[:, :3, 3]
    # Mean position near the centre and no two cameras nearly coincide.
    assert np.linalg.norm(eyes.mean(0)) < 0.05
    d = np.linalg.norm(eyes[:, None] - eyes[None], axis=-1) + np.eye(200) * 1e9
    assert d.min() > 0.3


@pytest.mark.parametrize("n", [1, 2, 3, 10, 40, 101])
def test_splits_are_disjoint_and_cover(n):
    s = split_views(n, SplitSpec(val=0.1, test=0.2), seed=1)
    all_ = s["train"] + s["val"] + s["test"]
    assert sorted(all_) == list(range(n))
    assert len(s["train"]) >= 1
    if n >= 3:
        assert s["test"] and s["val"]
    if n == 40:
        assert len(s["test"]) == 8 and len(s["val"]) == 4


def test_dead_leaves_has_contrast_at_pixel_scale_and_wraps():
    t = dead_leaves(512, 256, seed=0)
    assert t.shape == (256, 512, 3) and t.dtype == np.float32
    lum = t.mean(-1)
    assert lum.min() < 0.15 and lum.max() > 0.7  # luminance spread over the reflectance range
    edges = np.abs(np.diff(lum, axis=1)) > 0.05
    assert edges.mean() > 0.02  # many edges at the texel scale
    # Periodic in u: the wrap seam looks like any other column pair.
    seam = np.abs(lum[:, 0] - lum[:, -1]).mean()
    inner = np.abs(np.diff(lum, axis=1)).mean()
    assert seam < 3 * inner
    np.testing.assert_array_equal(t, dead_leaves(512, 256, seed=0))  # deterministic


def test_sky_envmap_is_brighter_above():
    env = sky_envmap()
    assert np.isfinite(env).all() and env.min() >= 0
    assert env[: env.shape[0] // 2].mean() > env[env.shape[0] // 2 :].mean()


@pytest.mark.parametrize("shape", ["sphere", "blob", "torus", "box"])
def test_builtin_shapes_are_closed_and_outward(shape):
    m = geometry.builtin_shape(shape, seed=1)
    tri = m.vertices[m.faces]
    volume = np.sum(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))) / 6
    assert volume > 0  # outward orientation
    assert m.uvs is not None and m.uvs.min() >= 0 and m.uvs.max() <= 1
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-9)
    assert geometry.point_inside(
        m, np.array([[0.0, 0.0, 0.0] if shape != "torus" else [0.75, 0, 0]])
    )[0]
    assert not geometry.point_inside(m, np.array([[3.0, 0.0, 0.0]]))[0]


def test_sphere_volume_closed_form():
    m = geometry.uv_sphere()
    tri = m.vertices[m.faces]
    volume = np.sum(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))) / 6
    assert volume == pytest.approx(4 / 3 * np.pi, rel=2e-3)


def test_transform_mesh_order_scale_rotate_translate():
    spec = MeshSpec(
        material="m", shape="box", scale=(2.0, 1.0, 1.0), rotate_deg=(0, 0, 90), translate=(0, 0, 5)
    )
    m = geometry.mesh_for_spec(spec, resolve=None)
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose(lo, [-1, -2, 4], atol=1e-9)
    np.testing.assert_allclose(hi, [1, 2, 6], atol=1e-9)
