"""Mitsuba 3 back end: the only module that imports mitsuba / drjit.

It turns a :class:`~synth.scene.SceneSpec` (already resolved into world-space meshes and texture
arrays) into a Mitsuba scene dict, path-traces RGBA images, and ray-casts exact per-pixel ground
truth at pixel centres with the scene's own ray intersection.

Ground-truth semantics (documented in docs/synth.md and meta.json):
    * ``z_depth``: distance along the camera's optical axis from the camera centre to the first
      surface hit through the pixel centre, in scene units; **0 where the ray hits nothing**.
    * ``ray_t``: Euclidean distance from the camera centre to that hit (0 where none).
    * ``normal``: world-space unit shading normal (interpolated vertex normal) at the hit; 0 where
      none.
    * ``mask``: 1 where the pixel-centre ray hits geometry.
The truth is ray-cast, not taken from Mitsuba's ``aov`` integrator
(docs/decisions.md#synth-ground-truth-by-ray-casting).

Film: ``hdrfilm`` with a box reconstruction filter, so each pixel is the average radiance over its
footprint, RGBA with alpha premultiplied.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.core.conventions import Pinhole, mitsuba_from_opengl
from synth.scene import EnvironmentSpec, LightSpec, MaterialSpec, SceneSpec
from synth.variant import VariantChoice, choose_variant

log = logging.getLogger(__name__)

_mi = None  # the mitsuba module once initialised
_choice: VariantChoice | None = None


def init_mitsuba(choice: VariantChoice | None = None) -> VariantChoice:
    """Select a variant (see :mod:`synth.variant`) and import Mitsuba. Idempotent per variant."""
    global _mi, _choice
    choice = choice or _choice or choose_variant()
    import mitsuba as mi

    try:
        mi.set_variant(choice.variant)
    except Exception as e:  # e.g. cuda variant without a usable driver
        if choice.variant.startswith("cuda"):
            log.warning(
                "%s failed to initialise (%s); choosing again without the GPU", choice.variant, e
            )
            import os

            os.environ["NERFLAB_MITSUBA_VARIANT"] = ""
            fallback = choose_variant()
            if fallback.variant.startswith("cuda"):
                fallback = VariantChoice(
                    "scalar_rgb", None, "scalar_rgb fallback: cuda variant failed"
                )
            mi.set_variant(fallback.variant)
            choice = fallback
        else:
            raise
    if _choice is None or _choice.variant != choice.variant:
        log.info("Mitsuba variant: %s", choice.reason)
    _mi, _choice = mi, choice
    return choice


def _rgb(value) -> dict:
    v = np.broadcast_to(np.asarray(value, np.float64), (3,))
    return {"type": "rgb", "value": v.tolist()}


def _bitmap(arr: np.ndarray, wrap: str = "repeat", repeat: float = 1.0) -> dict:
    mi = _mi
    d = {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(arr, dtype=np.float32)),
        "wrap_mode": wrap,
        "filter_type": "bilinear",
        "raw": True,
    }
    if repeat != 1.0:
        d["to_uv"] = mi.ScalarTransform4f().scale([float(repeat), float(repeat), 1.0])
    return d


def _material_dict(mat: MaterialSpec, texture: np.ndarray | None) -> dict:
    repeat = mat.texture.repeat if mat.texture is not None else 1.0
    base = _bitmap(texture, repeat=repeat) if texture is not None else _rgb(mat.color)
    if mat.type == "diffuse":
        return {"type": "diffuse", "reflectance": base}
    if mat.type == "plastic":
        return {
            "type": "roughplastic",
            "distribution": "ggx",
            "alpha": float(mat.roughness),
            "int_ior": float(mat.ior),
            "diffuse_reflectance": base,
        }
    if mat.type == "conductor":
        return {
            "type": "roughconductor",
            "distribution": "ggx",
            "alpha": float(mat.roughness),
            "material": mat.conductor,
        }
    if mat.type == "emitter":
        return {"type": "diffuse", "reflectance": _rgb(0.0)}
    raise ValueError(f"unknown material type {mat.type!r}")


def _env_dict(env: EnvironmentSpec, env_image: np.ndarray | None) -> dict:
    mi = _mi
    if env.type == "constant":
        return {"type": "constant", "radiance": _rgb(env.radiance)}
    # Lat-long maps: Mitsuba's envmap has +Y up in its local frame; our world is +Z up.
    scale = float(np.mean(np.asarray(env.radiance, np.float64)))
    return {
        "type": "envmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(env_image, dtype=np.float32)),
        "scale": scale,
        "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90.0),
    }


def _light_dict(light: LightSpec) -> dict:
    if light.type == "directional":
        return {
            "type": "directional",
            "direction": list(map(float, light.direction)),
            "irradiance": _rgb(light.irradiance),
        }
    return {
        "type": "point",
        "position": list(map(float, light.position)),
        "intensity": _rgb(light.intensity),
    }


class GroundTruth(NamedTuple):
    z_depth: np.ndarray  # [h, w] float32, 0 where no hit
    ray_t: np.ndarray  # [h, w] float32, 0 where no hit
    normal: np.ndarray  # [h, w, 3] float32 world-space, 0 where no hit
    mask: np.ndarray  # [h, w] bool


def _truth(
    p: np.ndarray,
    n: np.ndarray,
    valid: np.ndarray,
    mask: np.ndarray,
    eye: np.ndarray,
    forward: np.ndarray,
    h: int,
    w: int,
) -> GroundTruth:
    """Hits ``p``, normals ``n`` ``[h*w, 3]`` (valid where ``valid``) -> z-depth, ray distance,
    normals, mask."""
    rel = p - eye
    z = np.where(valid, rel @ forward, 0.0)
    t = np.where(valid, np.linalg.norm(rel, axis=1), 0.0)
    n = np.where(valid[:, None], n, 0.0)
    return GroundTruth(
        z.reshape(h, w).astype(np.float32),
        t.reshape(h, w).astype(np.float32),
        n.reshape(h, w, 3).astype(np.float32),
        mask.reshape(h, w),
    )


@dataclass
class Renderer:
    """A loaded Mitsuba scene whose camera pose can be changed per view.

    ``cam`` is the film's pinhole (a wider one than the dataset's camera when the lens distorts);
    ``objects`` a second scene of the object meshes alone (None when every mesh is an object), which
    tells the object's pixels from the background geometry's in :meth:`cast`. ``sensor`` is the
    scene's own sensor, or one made apart by :meth:`with_film` (its pose parameter then is
    ``to_world`` instead of ``sensor.to_world``).
    """

    scene: object
    params: object
    sensor: object
    cam: Pinhole
    spp: int
    variant: str
    objects: object = None
    sensor_dict: dict | None = None  # the sensor's Mitsuba dict (:meth:`with_film` copies it)
    pose_key: str = "sensor.to_world"  # the sensor's pose in ``params``

    def set_pose(self, world_from_cam_opengl: np.ndarray) -> None:
        mi = _mi
        m = mitsuba_from_opengl(world_from_cam_opengl)
        self.params[self.pose_key] = mi.Transform4f(m.astype(np.float64).tolist())
        self.params.update()

    def with_film(self, cam: Pinhole) -> "Renderer":
        """The same loaded scene seen through a second sensor whose film is ``cam`` (same field of
        view and optical axis, another pixel count: a coarser scale of the multi-scale benchmark).

        A sensor alone is loaded, not the scene again; the film keeps the box reconstruction filter,
        so each pixel is still the mean radiance over its (now larger) footprint."""
        mi = _mi
        if not np.isclose(cam.camera_angle_x, self.cam.camera_angle_x, rtol=0, atol=1e-9):
            raise ValueError(
                f"with_film keeps the field of view {self.cam.camera_angle_x:.9f} rad; "
                f"got a camera of {cam.camera_angle_x:.9f} rad"
            )
        d = dict(self.sensor_dict)
        d["film"] = {**d["film"], "width": int(cam.w), "height": int(cam.h)}
        sensor = mi.load_dict(d)
        return dataclasses.replace(
            self, params=mi.traverse(sensor), sensor=sensor, cam=cam, pose_key="to_world"
        )

    def render(
        self, world_from_cam_opengl: np.ndarray, seed: int, spp: int | None = None
    ) -> np.ndarray:
        """Path-traced ``[h, w, 4]`` float32 linear RGBA (alpha premultiplied) of the film
        ``cam``."""
        mi = _mi
        self.set_pose(world_from_cam_opengl)
        img = mi.render(self.scene, sensor=self.sensor, seed=int(seed), spp=int(spp or self.spp))
        return np.array(img, dtype=np.float32).reshape(self.cam.h, self.cam.w, -1)[..., :4]

    def sensor_rays(self, world_from_cam_opengl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's own rays at pixel centres: ``(origins, directions)`` of shape ``[h, w, 3]``.

        Mitsuba moves ray origins to the near-clip plane; they are returned as Mitsuba gives them.
        """
        mi = _mi
        self.set_pose(world_from_cam_opengl)
        w, h = self.cam.w, self.cam.h
        if self.variant.startswith("scalar"):
            o = np.empty((h, w, 3))
            d = np.empty((h, w, 3))
            for j in range(h):
                for i in range(w):
                    ray, _ = self.sensor.sample_ray(
                        0.0, 0.5, mi.Point2f((i + 0.5) / w, (j + 0.5) / h), mi.Point2f(0.5, 0.5)
                    )
                    o[j, i], d[j, i] = ray.o, ray.d
            return o, d
        jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        pos = mi.Point2f(
            ((ii + 0.5) / w).ravel().astype(np.float32), ((jj + 0.5) / h).ravel().astype(np.float32)
        )
        ray, _ = self.sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        o = np.array(ray.o, np.float64).T.reshape(h, w, 3)
        d = np.array(ray.d, np.float64).T.reshape(h, w, 3)
        return o, d

    def ground_truth(self, world_from_cam_opengl: np.ndarray) -> GroundTruth:
        """Exact depth, normals and mask by ray-casting pixel centres (see module docstring)."""
        mi = _mi
        self.set_pose(world_from_cam_opengl)
        w, h = self.cam.w, self.cam.h
        eye = np.asarray(world_from_cam_opengl, np.float64)[:3, 3]
        forward = -np.asarray(world_from_cam_opengl, np.float64)[:3, 2]
        if self.variant.startswith("scalar"):
            p = np.zeros((h * w, 3))
            n = np.zeros((h * w, 3))
            valid = np.zeros(h * w, bool)
            k = 0
            for j in range(h):
                for i in range(w):
                    ray, _ = self.sensor.sample_ray(
                        0.0, 0.5, mi.Point2f((i + 0.5) / w, (j + 0.5) / h), mi.Point2f(0.5, 0.5)
                    )
                    si = self.scene.ray_intersect(ray)
                    if si.is_valid():
                        valid[k] = True
                        p[k] = si.p
                        n[k] = si.sh_frame.n
                    k += 1
        else:
            jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
            pos = mi.Point2f(
                ((ii + 0.5) / w).ravel().astype(np.float32),
                ((jj + 0.5) / h).ravel().astype(np.float32),
            )
            ray, _ = self.sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
            si = self.scene.ray_intersect(ray)
            valid = np.array(si.is_valid(), bool)
            p = np.array(si.p, np.float64).T
            n = np.array(si.sh_frame.n, np.float64).T
        return _truth(p, n, valid, valid, eye, forward, h, w)

    def cast(self, world_from_cam_opengl: np.ndarray, directions_world: np.ndarray) -> GroundTruth:
        """Exact truth along given rays from the camera centre (``[h, w, 3]`` world directions, any
        length): depth, normals and the object mask (pixels whose first hit is an object mesh)."""
        m = np.asarray(world_from_cam_opengl, np.float64)
        eye, forward = m[:3, 3], -m[:3, 2]
        h, w = directions_world.shape[:2]
        d = directions_world.reshape(-1, 3) / np.linalg.norm(
            directions_world.reshape(-1, 3), axis=1, keepdims=True
        )
        p, n, valid = self._intersect(self.scene, eye, d)
        mask = valid
        if self.objects is not None:
            p_obj, _, hit_obj = self._intersect(self.objects, eye, d)
            same = np.linalg.norm(p_obj - p, axis=1) <= 1e-5 * np.maximum(
                np.linalg.norm(p - eye, axis=1), 1.0
            )
            mask = valid & hit_obj & same
        return _truth(p, n, valid, mask, eye, forward, h, w)

    def _intersect(self, scene, eye: np.ndarray, d: np.ndarray):
        """``(points [n, 3], shading normals [n, 3], hit [n])`` of unit rays ``d`` from ``eye``."""
        mi = _mi
        if self.variant.startswith("scalar"):
            p, n, valid = np.zeros_like(d), np.zeros_like(d), np.zeros(len(d), bool)
            for k in range(len(d)):
                si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*eye), mi.Vector3f(*d[k])))
                if si.is_valid():
                    valid[k], p[k], n[k] = True, si.p, si.sh_frame.n
            return p, n, valid
        o = np.broadcast_to(eye, d.shape).astype(np.float32)
        ray = mi.Ray3f(
            mi.Point3f(*[o[:, i].copy() for i in range(3)]),
            mi.Vector3f(*[d[:, i].astype(np.float32).copy() for i in range(3)]),
        )
        si = scene.ray_intersect(ray)
        return (
            np.array(si.p, np.float64).T,
            np.array(si.sh_frame.n, np.float64).T,
            np.array(si.is_valid(), bool),
        )


def build_renderer(
    scene: SceneSpec,
    ply_paths: list[Path],
    textures: dict[str, np.ndarray],
    env_image: np.ndarray | None,
    cam: Pinhole,
    spp: int,
    max_depth: int,
    near_clip: float,
    far_clip: float,
    choice: VariantChoice | None = None,
    aperture_radius: float = 0.0,
    focus_distance: float = 0.0,
) -> Renderer:
    """Load the Mitsuba scene. ``textures`` maps material name -> ``[h, w, 3]`` linear texture;
    ``cam`` is the film's pinhole; a positive ``aperture_radius`` makes the sensor a thin lens
    focused at ``focus_distance``."""
    choice = init_mitsuba(choice)
    mi = _mi
    t0 = time.perf_counter()
    sensor = {
        "type": "perspective",
        "fov": float(np.degrees(cam.camera_angle_x)),
        "fov_axis": "x",
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "to_world": mi.ScalarTransform4f(),
        "film": {
            "type": "hdrfilm",
            "width": cam.w,
            "height": cam.h,
            "pixel_format": "rgba",
            "component_format": "float32",
            "rfilter": {"type": "box"},
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    if aperture_radius > 0:
        sensor.update(
            type="thinlens",
            aperture_radius=float(aperture_radius),
            focus_distance=float(focus_distance),
        )
    d: dict = {
        "type": "scene",
        "integrator": {
            "type": "path",
            "max_depth": int(max_depth),
            "hide_emitters": not scene.background.visible,
        },
        "sensor": sensor,
        "environment": _env_dict(scene.lighting.environment, env_image),
    }
    for name, mat in scene.materials.items():
        d[f"bsdf_{name}"] = _material_dict(mat, textures.get(name))
    for i, (mesh, ply) in enumerate(zip(scene.meshes, ply_paths)):
        shape = {
            "type": "ply",
            "filename": str(ply),
            "face_normals": False,
            "bsdf": {"type": "ref", "id": f"bsdf_{mesh.material}"},
        }
        mat = scene.materials[mesh.material]
        if mat.type == "emitter":
            shape["emitter"] = {"type": "area", "radiance": _rgb(mat.radiance)}
        d[f"mesh_{i}"] = shape
    for i, light in enumerate(scene.lighting.lights):
        d[f"light_{i}"] = _light_dict(light)
    loaded = mi.load_dict(d)
    params = mi.traverse(loaded)
    objects = None
    if len(scene.object_meshes) < len(scene.meshes):
        objects = mi.load_dict(
            {
                "type": "scene",
                **{
                    f"mesh_{i}": {"type": "ply", "filename": str(ply_paths[i])}
                    for i in scene.object_meshes
                },
            }
        )
    log.debug("Mitsuba scene loaded in %.2f s", time.perf_counter() - t0)
    return Renderer(
        loaded, params, loaded.sensors()[0], cam, int(spp), choice.variant, objects, sensor
    )


def current_choice() -> VariantChoice | None:
    """The variant in use (None before :func:`init_mitsuba`)."""
    return _choice
