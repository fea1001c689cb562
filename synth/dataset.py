"""Render a ground-truth multi-view dataset: the synth stage's core (no printing, no argparse).

Output layout (``DIR``)::

    transforms.json       nerfstudio / instant-ngp convention (OpenGL camera-to-world poses)
    meta.json             resolved scene + config, AABB, view-dependent materials, versions, timings
    images/r_000.png      sRGB RGBA, straight alpha (transparent background unless it is visible)
    images_white/...png   sRGB RGB composited over white in linear space (for SfM tools)
    exr/r_000.exr         linear HDR: R G B A (premultiplied), Z (z-depth), N.X N.Y N.Z (normals)
    depth/r_000.npy       float32 [h, w] z-depth, exact (``depth_npy_path``)
    depth/r_000.png       the same as a 16-bit PNG in ``depth_unit_scale_factor`` units (mm where
                          the deepest view fits; ``depth_file_path``, :mod:`pipeline.core.depthio`)
    masks/r_000.png       8-bit 255 where the pixel-centre ray first hits an object mesh (not the
                          ground or walls of role "background")
    meshes/mesh_0.ply     the world-space meshes as rendered (ground-truth geometry)

Depth is z-depth: the distance from the camera centre along the optical axis (not along the ray),
in scene units, exactly at the pixel centre; 0 = no surface. The ``aabb`` (transforms.json,
meta.json) bounds the object meshes; background geometry (a ground plane, a room) lies outside it.
With capture artefacts (:mod:`synth.artefacts`) the PNGs are what the camera records, the EXR the
radiance that reached the sensor (lens and shutter included, before exposure, white balance and
noise); depth, normals and masks are exact at the pixel centres of the recorded (distorted) camera,
posed at mid-shutter. A distorted dataset says ``camera_model: OPENCV`` with its ``k1 k2 p1 p2``.
Before writing, :func:`render_dataset` checks the memory one view needs
(:func:`render_memory_bytes`) and takes the lock ``PARENT/.DIR.lock``: a second writer is refused.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.core import imageio
from pipeline.core.conventions import Pinhole, pixel_rays_opengl
from pipeline.core.depthio import NERFSTUDIO_DEPTH_UNIT, write_depth_pngs
from pipeline.core.distortion import check_invertible, distorted_from_pinhole, ideal_coverage
from pipeline.core.fsutil import (
    atomic_directory,
    directory_lock,
    fingerprint,
    package_versions,
    sha256_file,
    write_json_atomic,
)
from pipeline.core.interop import ngp_aabb_scale
from pipeline.core.machine import check_memory
from synth import meshes as geometry
from synth import mitsuba_render as mr
from synth import multiscale as ms
from synth.artefacts import (
    SHUTTER_STEPS,
    CaptureSpec,
    ViewCapture,
    apply_capture,
    captures_json,
    shutter_poses,
    view_captures,
)
from synth.layouts import LAYOUTS, MARKER, write_layout
from synth.rig import camera_poses, dolly_poses, split_views, two_orbit_poses
from synth.scene import SceneError, SceneSpec, get_scene, scene_to_dict
from synth.textures import make_texture, sky_envmap

log = logging.getLogger(__name__)

FORMAT_VERSION = 2  # bump when the dataset layout changes (2: depth PNGs beside the .npy)
# Dr.Jit indexes its arrays with 32-bit integers and the film holds an image as one array of
# pixels x channels (RGBA + weight: 5); 8 channels of margin put the largest image at 23170^2.
MAX_RES = int((2**32 // 8) ** 0.5)
# Peak memory of one view beyond what the process holds before rendering: bytes per pixel (float64
# ground-truth ray casts, the film, PNG/EXR encoding) plus a fixed part (LLVM JIT, the scene),
# independent of spp; measured, then rounded up to stay conservative
# (docs/results/synth-modules.md#synthdataset-render-memory).
RENDER_BYTES_PER_PIXEL = 256
RENDER_BYTES_FIXED = 1024 * 2**20


@dataclass(frozen=True)
class RenderConfig:
    res: int = 256  # image width and height in pixels
    views: int = 40  # number of cameras on the rig (all splits together)
    spp: int = 64  # path-tracer samples per pixel
    seed: int = 0  # base seed: view k is rendered with seed + k; also seeds the rig and splits
    max_depth: int = 6  # path-tracer maximum path length
    # nerflab (full truth), blender (NeRF-synthetic, no aabb/meta), nerfstudio (as ns-process-data
    # writes it: depth PNGs in mm), images (bare folder), capture (see synth.layouts)
    layout: str = "nerflab"
    # camera artefacts (synth.artefacts); None: the scene's own (clean for most)
    capture: CaptureSpec | None = None
    # images layout: JPEG files at this quality (1..100) instead of PNG
    jpeg_quality: int | None = None
    # the multi-scale benchmark (synth.multiscale: 4 scales a view, near and far spheres, a dolly);
    # None: the scene's camera.multiscale
    multiscale: bool | None = None

    def validate(self) -> None:
        if self.res <= 0:
            raise SceneError(
                f"res (image width = height) must be a positive number of pixels, got {self.res}"
            )
        if self.res > MAX_RES:
            raise SceneError(
                f"res {self.res} makes images of {self.res**2} pixels; the renderer holds an image "
                f"in arrays indexed by 32-bit integers, which limits res to {MAX_RES}"
            )
        if self.views <= 0:
            raise SceneError(f"views must be a positive number of cameras, got {self.views}")
        if self.spp <= 0:
            raise SceneError(f"spp (samples per pixel) must be positive, got {self.spp}")
        if self.max_depth <= 0:
            raise SceneError(f"max_depth must be positive, got {self.max_depth}")
        if self.capture is not None:
            self.capture.validate()
        if self.jpeg_quality is not None:
            if not 1 <= self.jpeg_quality <= 100:
                raise SceneError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
            if self.layout not in ("images", "capture"):
                raise SceneError(
                    f"jpeg_quality applies to the images layout (a bare folder of JPEGs), "
                    f"not to {self.layout!r}, whose PNGs carry alpha"
                )
        if self.layout not in LAYOUTS:
            raise SceneError(
                f"unknown dataset layout {self.layout!r}; choose one of {list(LAYOUTS)}"
            )
        if self.multiscale:
            self._validate_multiscale()

    def _validate_multiscale(self) -> None:
        k = ms.DIVISOR
        if self.res % k:
            raise SceneError(
                f"multiscale renders every view at 1/2, 1/4 and 1/{k} of res with the same camera: "
                f"res must be divisible by {k} (so that a coarse pixel covers exactly 2^k x 2^k "
                f"pixels and every film stays centred on the principal point), got {self.res}; "
                f"use {max(k, self.res // k * k)}"
            )
        if self.layout not in ("nerflab", "blender"):
            raise SceneError(
                f"multiscale is written in the nerflab or the blender layout (per-frame sizes and "
                f"intrinsics); {self.layout!r} holds one image size"
            )
        if self.capture is not None and self.capture.active:
            raise SceneError(
                "multiscale is a clean benchmark: capture artefacts (noise, blur and distortion in "
                "full-scale pixels) are not rendered at its coarser scales; turn them off (a clean "
                "capture), or render the capture without multiscale"
            )


@dataclass(frozen=True)
class SynthResult:
    out_dir: Path
    skipped: bool  # True when an up-to-date dataset was already there
    n_views: int
    variant: str
    seconds_total: float
    seconds_per_view: float
    splits: dict


@dataclass
class PreparedScene:
    """Everything resolved and checked before any rendering starts."""

    scene: SceneSpec
    config: RenderConfig
    meshes: list
    poses: np.ndarray  # [n, 4, 4] OpenGL camera-to-world
    cam: Pinhole  # the recorded camera (with the lens's distortion)
    splits: dict
    textures: dict
    env_image: np.ndarray | None
    inputs: dict  # input file -> sha256
    fingerprint: str
    # the wider ideal pinhole rendered and resampled when the lens distorts
    film: Pinhole | None = None
    # multiscale: [n] bool, True where the view stands on the far sphere (None without)
    far: np.ndarray | None = None
    # multiscale: [DOLLY_FRAMES, 4, 4] OpenGL camera-to-world poses of the dolly (None without)
    dolly: np.ndarray | None = None

    @property
    def capture(self) -> CaptureSpec:
        return self.config.capture

    @property
    def object_meshes(self) -> list:
        return [self.meshes[i] for i in self.scene.object_meshes]

    @property
    def levels(self) -> int:
        """Scales rendered per view: 4 with multiscale (``synth.multiscale.SCALES``), else 1."""
        return len(ms.SCALES) if self.config.multiscale else 1

    @property
    def all_poses(self) -> np.ndarray:
        """``[n (+ dolly frames), 4, 4]``: every camera rendered, the dolly's after the views'."""
        return self.poses if self.dolly is None else np.concatenate([self.poses, self.dolly])

    @property
    def renders(self) -> int:
        """Images path-traced in all (each view at every scale, the dolly's frames)."""
        return len(self.poses) * self.levels + (0 if self.dolly is None else len(self.dolly))


def _resolve_image(scene: SceneSpec, file: str, what: str) -> np.ndarray:
    path = scene.resolve(file)
    try:
        return imageio.read_image_linear(path)
    except (OSError, ValueError) as e:
        raise SceneError(f"{path}: cannot read {what}: {e}") from e


def prepare(scene_name_or_file: str | SceneSpec, config: RenderConfig) -> PreparedScene:
    """Load, build and validate everything; raises :class:`SceneError` before any rendering."""
    config.validate()
    scene = (
        scene_name_or_file
        if isinstance(scene_name_or_file, SceneSpec)
        else get_scene(scene_name_or_file)
    )
    scene.validate()
    if config.capture is None:  # the scene's camera unless the caller names one
        config = dataclasses.replace(config, capture=scene.capture)
    if config.multiscale is None:  # ... and so is the multi-scale setting
        config = dataclasses.replace(config, multiscale=scene.camera.multiscale)
    config.validate()  # again, with the scene's settings resolved
    meshes = []
    inputs: dict[str, str] = {}
    for spec in scene.meshes:
        if spec.file:
            path = scene.resolve(spec.file)
            mesh = geometry.mesh_for_spec(spec, scene.resolve)
            inputs[str(path)] = sha256_file(path)
        else:
            mesh = geometry.mesh_for_spec(spec, scene.resolve)
        meshes.append(mesh)
    far = dolly = None
    if config.multiscale:
        rig = two_orbit_poses(scene.camera, config.views, scene.camera.far_factor, config.seed)
        poses, far = rig
        direction = poses[0, :3, 3] - np.asarray(scene.camera.target, np.float64)
        dolly = dolly_poses(scene.camera, direction, ms.DOLLY_FRAMES, ms.DOLLY_FROM, ms.DOLLY_TO)
    else:
        poses = camera_poses(scene.camera, config.views, config.seed)
    _check_cameras_outside(
        scene, meshes, poses if dolly is None else np.concatenate([poses, dolly]), len(poses)
    )
    textures = {}
    for name, mat in scene.materials.items():
        if mat.texture is None:
            continue
        if mat.texture.kind == "image":
            path = scene.resolve(mat.texture.file)
            textures[name] = _resolve_image(
                scene, mat.texture.file, f"texture of material {name!r}"
            )
            inputs[str(path)] = sha256_file(path)
        else:
            textures[name] = make_texture(mat.texture)
    env = scene.lighting.environment
    env_image = None
    if env.type == "sky":
        env_image = sky_envmap(
            sun_elevation_deg=env.sun_elevation_deg, sun_azimuth_deg=env.sun_azimuth_deg
        )
    elif env.type == "envmap" and env.texture is not None:
        env_image = make_texture(env.texture)
    elif env.type == "envmap":
        env_image = _resolve_image(scene, env.file, "environment map")
        inputs[str(scene.resolve(env.file))] = sha256_file(scene.resolve(env.file))
    cam, film = cameras(
        config.res, scene.camera.fov_deg, config.capture, f"scene {scene.name!r} capture"
    )
    splits = split_views(config.views, scene.splits, config.seed)
    scene_dict = _fingerprinted_scene(scene, config.multiscale)
    config_dict = dataclasses.asdict(config)
    # settings at their defaults stay out of the fingerprint, so that datasets rendered before the
    # settings existed keep theirs (docs/decisions.md#synth-dataset-fingerprints)
    if config.layout == "nerflab":
        del config_dict["layout"]
    if not config.capture.active:
        del config_dict["capture"]
    if config.jpeg_quality is None:
        del config_dict["jpeg_quality"]
    if config.multiscale:
        config_dict["multiscale"] = ms.fingerprint_part(scene.camera.far_factor)
    else:
        del config_dict["multiscale"]
    fp = fingerprint(
        {
            "format": FORMAT_VERSION,
            "scene": scene_dict,
            "config": config_dict,
            "inputs": sorted(inputs.values()),
        }
    )
    return PreparedScene(
        scene, config, meshes, poses, cam, splits, textures, env_image, inputs, fp, film, far, dolly
    )


def _check_cameras_outside(scene: SceneSpec, meshes: list, poses: np.ndarray, n_views: int) -> None:
    """Refuse a camera inside an object mesh: one of the ``n_views`` views, or a dolly frame (the
    poses after them)."""
    for i, (spec, mesh) in enumerate(zip(scene.meshes, meshes)):
        if spec.role != "object":
            # a ground plane or a room: open surfaces the cameras stand on or in
            continue
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        eyes = poses[:, :3, 3]
        near_box = np.all((eyes >= lo) & (eyes <= hi), axis=1)
        if near_box.any():
            inside = geometry.point_inside(mesh, eyes[near_box])
            if inside.any():
                view = int(np.flatnonzero(near_box)[np.flatnonzero(inside)[0]])
                what = f"camera {view}" if view < n_views else f"dolly frame {view - n_views}"
                raise SceneError(
                    f"scene {scene.name!r}: {what} at "
                    f"{np.round(eyes[view], 4).tolist()} is inside "
                    f"mesh {spec.name or spec.file or spec.shape!r}; increase camera.radius"
                )


def _fingerprinted_scene(scene: SceneSpec, multiscale: bool = False) -> dict:
    """The scene's dict without the fields added since format 1 where they hold their defaults.

    A dataset rendered before those fields existed keeps its fingerprint, and is not rendered again
    (docs/decisions.md#synth-dataset-fingerprints). The camera's ``multiscale`` is resolved into
    the render config (like ``views``); its ``far_factor`` counts only with ``multiscale``.
    """
    d = scene_to_dict(scene)
    d.pop("base_dir", None)
    d["camera"].pop("views")  # a default only: the views rendered are the render config's
    d["camera"].pop("multiscale")  # likewise
    if not multiscale:
        d["camera"].pop("far_factor")
    if not scene.capture.active:
        d.pop("capture")
    for key in ("layout", "jpeg_quality"):
        if not d[key]:
            d.pop(key)
    if d["splits"]["rule"] == "spread":
        d["splits"].pop("rule")
    for m in d["meshes"]:
        if m["role"] == "object":
            m.pop("role")
    textures = [m.get("texture") for m in d["materials"].values()] + [
        d["lighting"]["environment"].get("texture")
    ]
    for t in textures:
        if t is not None and t["repeat"] == 1.0:
            t.pop("repeat")
    if d["lighting"]["environment"]["texture"] is None:
        d["lighting"]["environment"].pop("texture")
    return d


FILM_DENSITY = 2  # film pixels per recorded pixel (each axis) when the lens distorts


def cameras(
    res: int, fov_deg: float, capture: CaptureSpec, where: str
) -> tuple[Pinhole, Pinhole | None]:
    """The recorded camera (square ``res``, horizontal ``fov_deg``, the lens's distortion) and, when
    the lens distorts, the film: an ideal pinhole at :data:`FILM_DENSITY` times the pixel density,
    centred on the same axis and wide enough to cover every distorted pixel (plus a 2-pixel margin
    for the bilinear lookup)."""
    ideal = Pinhole.from_fov_x(res, res, fov_deg)
    lens = capture.lens
    if lens.is_identity:
        return ideal, None
    cam = ideal._replace(distortion=lens)
    try:
        check_invertible(cam, lens, where)
    except ValueError as e:
        raise SceneError(str(e)) from e
    x0, x1, y0, y1 = ideal_coverage(cam, lens)
    k = FILM_DENSITY
    half_w = int(np.ceil(max(-x0, x1) * cam.fl_x * k)) + 2
    half_h = int(np.ceil(max(-y0, y1) * cam.fl_y * k)) + 2
    film = Pinhole(cam.fl_x * k, cam.fl_y * k, float(half_w), float(half_h), 2 * half_w, 2 * half_h)
    return cam, film


def _clip_range(meshes, poses) -> tuple[float, float]:
    """Near/far clip distances that bracket all geometry for every camera (with margin)."""
    lo, hi = geometry.aabb(meshes)  # all meshes: the background's too
    eyes = poses[:, :3, 3]
    nearest = np.linalg.norm(np.maximum(np.maximum(lo - eyes, 0), eyes - hi), axis=1)
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    farthest = np.max(np.linalg.norm(corners[None] - eyes[:, None], axis=-1))
    extent = float(np.linalg.norm(hi - lo))
    near = 0.5 * float(nearest.min()) if nearest.min() > 0 else 1e-4 * extent
    near = max(near, 1e-6 * max(extent, farthest))
    return near, 2.0 * float(farthest)


def is_up_to_date(out_dir: Path, fp: str) -> bool:
    meta = out_dir / "meta.json" if (out_dir / "meta.json").is_file() else out_dir / MARKER
    if not meta.is_file():
        return False
    try:
        m = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return m.get("fingerprint") == fp and m.get("complete") is True


def frame_name(i: int) -> str:
    return f"r_{i:03d}"


def make_renderer(prepared: PreparedScene, mesh_dir: Path, choice=None):
    """Write the world-space meshes as PLY into ``mesh_dir`` and load the Mitsuba scene."""
    p = prepared
    plys = []
    for i, mesh in enumerate(p.meshes):
        ply = Path(mesh_dir) / f"mesh_{i}.ply"
        geometry.write_ply(ply, mesh)
        plys.append(ply)
    near, far = _clip_range(p.meshes, p.all_poses)
    c = p.capture
    return mr.build_renderer(
        p.scene,
        plys,
        p.textures,
        p.env_image,
        p.film or p.cam,
        p.config.spp,
        p.config.max_depth,
        near,
        far,
        choice=choice,
        aperture_radius=c.aperture_radius,
        focus_distance=c.focus_distance or p.scene.camera.radius,
    )


class OutputDirError(SceneError):
    """The output directory holds something that is not this dataset (force allows replacing
    it)."""


class OutputPathError(SceneError):
    """The output path cannot become a dataset directory (it is a file); force does not change
    that."""


def render_memory_bytes(config: RenderConfig) -> int:
    """Estimated peak memory in bytes of rendering one view of ``config``
    (:data:`RENDER_BYTES_PER_PIXEL`, :data:`RENDER_BYTES_FIXED`); with multiscale, the films of
    the coarser scales too (each keeps its storage: ``res^2 (1/4 + 1/16 + 1/64)`` more pixels)."""
    pixels = config.res * config.res
    if config.multiscale:
        pixels = sum((config.res // s) ** 2 for s in ms.SCALES)
    if config.capture is not None and not config.capture.lens.is_identity:
        # the wider, denser film the distorted image is resampled from
        pixels += int((FILM_DENSITY * 1.5 * config.res) ** 2)
    return RENDER_BYTES_PER_PIXEL * pixels + RENDER_BYTES_FIXED


def check_render_memory(config: RenderConfig, allow: bool = False) -> None:
    """Refuse a resolution whose render would not fit in memory
    (:func:`~pipeline.core.machine.check_memory`)."""
    check_memory(render_memory_bytes(config), f"rendering {config.res}x{config.res}", allow=allow)


def check_output_dir(out_dir: Path, fingerprint_: str, force: bool) -> bool:
    """True when ``out_dir`` already holds this dataset; refuse to overwrite anything else."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputPathError(
            f"{out_dir}: exists and is not a directory; choose another output directory"
        )
    if not force and is_up_to_date(out_dir, fingerprint_):
        return True
    if out_dir.exists() and any(out_dir.iterdir()) and not force:
        raise OutputDirError(
            f"{out_dir}: exists and holds something else (another scene/config or not a "
            "dataset); replace it (force) or choose another output directory"
        )
    return False


def captured(rgba: np.ndarray, view: ViewCapture | None) -> np.ndarray:
    """``[h, w, 4]`` premultiplied RGBA as the view's camera records it: the artefacts act on the
    straight colour of covered pixels (alpha > 0), alpha is kept."""
    if view is None:
        return rgba
    a = rgba[..., 3:4]
    straight = np.where(a > 0, rgba[..., :3] / np.maximum(a, 1e-12), 0.0)
    return np.concatenate([apply_capture(straight, view) * a, a], -1).astype(np.float32)


def render_synth_view(
    p: PreparedScene, renderer, i: int, view: ViewCapture | None
) -> tuple[np.ndarray, object, float]:
    """``(rgba [h, w, 4] premultiplied, truth, seconds of the truth)`` of view ``i`` as the recorded
    camera sees it: the shutter's sub-frames averaged (their samples sum to the view's spp), the
    film resampled through the lens's distortion, the truth ray-cast at the recorded camera's pixel
    centres."""
    pose = p.poses[i]
    seed = p.config.seed + i
    shutter = (
        shutter_poses(pose, view, p.scene.camera.radius, p.cam.fl_x)
        if view is not None
        else pose[None]
    )
    # the view's spp samples per recorded pixel, shared among the film's denser pixels and the
    # sub-frames
    spp = max(1, p.config.spp // (len(shutter) * (FILM_DENSITY**2 if p.film is not None else 1)))
    if len(shutter) == 1:
        rgba = renderer.render(pose, seed=seed, spp=spp)
    else:
        rgba = np.mean(
            [renderer.render(q, seed=seed + 100003 * k, spp=spp) for k, q in enumerate(shutter)],
            axis=0,
        )
    if p.film is not None:
        rgba = distorted_from_pinhole(rgba, p.film, p.cam, p.cam.distortion, sub=FILM_DENSITY)
    t0 = time.perf_counter()
    if p.film is None and renderer.objects is None and p.capture.aperture_radius == 0:
        # the sensor's own rays (clean datasets)
        gt = renderer.ground_truth(pose)
    else:
        gt = renderer.cast(pose, pixel_rays_opengl(pose, p.cam).directions)
    return rgba.astype(np.float32), gt, time.perf_counter() - t0


def write_view(tmp: Path, name: str, rgba: np.ndarray, gt, view: ViewCapture | None = None) -> None:
    """The files of one view: sRGB PNG and PNG over white (as the camera records them, with the
    capture artefacts), EXR (the clean HDR radiance, depth, normals: the truth), depth, mask."""
    if not np.isfinite(rgba).all():
        raise RuntimeError(f"view {name}: the renderer produced non-finite pixels")
    recorded = captured(rgba, view)
    imageio.write_srgb_png(tmp / "images" / f"{name}.png", recorded)
    white = imageio.composite_over(recorded, 1.0)
    imageio.write_png(tmp / "images_white" / f"{name}.png", imageio.srgb_from_linear(white))
    imageio.write_exr(
        tmp / "exr" / f"{name}.exr",
        {
            "R": rgba[..., 0],
            "G": rgba[..., 1],
            "B": rgba[..., 2],
            "A": rgba[..., 3],
            "Z": gt.z_depth,
            "N.X": gt.normal[..., 0],
            "N.Y": gt.normal[..., 1],
            "N.Z": gt.normal[..., 2],
        },
    )
    np.save(tmp / "depth" / f"{name}.npy", gt.z_depth)
    imageio.write_png(tmp / "masks" / f"{name}.png", gt.mask.astype(np.float32))


def render_views(p: PreparedScene, renderer, tmp: Path, progress=None) -> tuple[list[dict], dict]:
    """Render and ray-cast every view into ``tmp`` (with multiscale, at every scale); returns the
    transforms.json frames (every view at full scale first, then at each coarser scale) and the
    per-view timings. ``progress()`` is called after each image rendered."""
    timings = {"render_s": [], "ground_truth_s": [], "coarser_scales_s": []}
    frames, coarser = [], [[] for _ in range(p.levels - 1)]
    views = (
        view_captures(p.config.capture, len(p.poses), p.config.seed)
        if p.config.capture.active
        else None
    )
    scaled = [renderer.with_film(ms.scale_camera(p.cam, k)) for k in range(1, p.levels)]
    for i, pose in enumerate(p.poses):
        name = frame_name(i)
        t0 = time.perf_counter()
        rgba, gt, gt_s = render_synth_view(p, renderer, i, views[i] if views else None)
        timings["render_s"].append(time.perf_counter() - t0 - gt_s)
        timings["ground_truth_s"].append(gt_s)
        write_view(tmp, name, rgba, gt, views[i] if views and p.capture.sensor_active else None)
        frame = _frame_entry(name, pose, i, p.splits)
        frames.append({**frame, **ms.scale_keys(p.cam, 0)} if scaled else frame)
        if progress:
            progress()
        t0 = time.perf_counter()
        for k, r in enumerate(scaled, start=1):
            # the view's spp per pixel and its seed at every scale (clean views only)
            rgba = r.render(pose, seed=p.config.seed + i)
            if r.objects is None:
                gt = r.ground_truth(pose)
            else:  # background geometry: the object mask needs the objects' own scene
                gt = r.cast(pose, pixel_rays_opengl(pose, r.cam).directions)
            ms.write_scale_view(tmp, name, k, rgba, gt)
            coarser[k - 1].append(ms.scale_frame(name, k, pose, p.cam, frame["split"]))
            if progress:
                progress()
        if scaled:
            timings["coarser_scales_s"].append(time.perf_counter() - t0)
    return frames + [f for level in coarser for f in level], timings


def transforms_json(
    p: PreparedScene, frames: list[dict], depth_unit: float = NERFSTUDIO_DEPTH_UNIT
) -> dict:
    """transforms.json: nerfstudio / instant-ngp keys, the AABB and the split lists."""
    lo, hi = geometry.aabb(p.object_meshes)
    names = ms.split_filenames(p.splits, [frame_name(i) for i in range(len(p.poses))], p.levels)
    d = p.cam.distortion
    return {
        "camera_model": "PINHOLE" if d.is_identity else "OPENCV",
        "fl_x": p.cam.fl_x,
        "fl_y": p.cam.fl_y,
        "cx": p.cam.cx,
        "cy": p.cam.cy,
        "w": p.cam.w,
        "h": p.cam.h,
        "camera_angle_x": p.cam.camera_angle_x,
        **d.as_json(),
        "is_fisheye": False,  # k1 k2 k3 k4 p1 p2: nerfstudio's and instant-ngp's OpenCV keys
        "aabb": [lo.tolist(), hi.tolist()],
        # instant-ngp (at its default scale 0.33 and offset 0.5)
        "aabb_scale": ngp_aabb_scale(lo, hi),
        "background": "visible" if p.scene.background.visible else "transparent",
        "depth_semantics": (
            "z_depth from camera centre along the optical axis, scene units, 0 = no surface"
        ),
        "depth_unit_scale_factor": depth_unit,  # the depth PNGs' unit (nerfstudio's key)
        "frames": frames,
        "train_filenames": names["train"],
        "val_filenames": names["val"],
        "test_filenames": names["test"],
    }


def meta_json(p: PreparedScene, variant: str, timings: dict) -> dict:
    """meta.json: the resolved scene and config, the truth's semantics, versions and timings."""
    lo, hi = geometry.aabb(p.object_meshes)
    vertices = np.concatenate([m.vertices for m in p.object_meshes])
    return {
        "stage": "synth",
        "format_version": FORMAT_VERSION,
        "complete": True,
        "fingerprint": p.fingerprint,
        "scene": scene_to_dict(p.scene),
        "config": dataclasses.asdict(p.config),
        "aabb": [lo.tolist(), hi.tolist()],
        "scene_radius": float(np.max(np.linalg.norm(vertices - 0.5 * (lo + hi), axis=1))),
        "near_far_clip": list(_clip_range(p.meshes, p.all_poses)),
        "view_dependent_materials": p.scene.view_dependent_materials,
        "view_dependent": bool(p.scene.view_dependent_materials),
        "background": {
            "visible": p.scene.background.visible,
            "png_alpha": "straight",
            "exr_alpha": "premultiplied",
            "images_white": "composited over linear white (1, 1, 1) then sRGB-encoded",
        },
        "depth": (
            "z_depth: camera centre to surface along the optical axis at the pixel centre, "
            "scene units; 0 where the pixel-centre ray hits nothing"
        ),
        "normals": "world-space unit shading normals at the pixel-centre hit; 0 where none",
        "splits": p.splits,
        "camera": camera_json(p),
        "capture": {
            "spec": dataclasses.asdict(p.config.capture),
            "views": captures_json(view_captures(p.config.capture, len(p.poses), p.config.seed)),
            "applies_to": (
                "images/ and images_white/ (what the camera records); exr/ keeps the radiance "
                "reaching the sensor (lens and shutter included, no drift or noise)"
            ),
            "shutter_steps": SHUTTER_STEPS if p.capture.motion_blur_px > 0 else 1,
            "focus_distance": (p.capture.focus_distance or p.scene.camera.radius)
            if p.capture.aperture_radius > 0
            else None,
        }
        if p.config.capture.active
        else None,
        "renderer": {
            "variant": variant,
            "reason": getattr(mr.current_choice(), "reason", ""),
            "integrator": "path",
            "max_depth": p.config.max_depth,
            "spp": p.config.spp,
            "reconstruction_filter": "box",
            "seeds": f"seed + view index (base {p.config.seed})",
        },
        "inputs": p.inputs,
        "versions": package_versions(),
        "timings": {
            "total_s": timings["total_s"],
            "scene_load_s": timings["scene_load_s"],
            "render_s_per_view_median": float(np.median(timings["render_s"])),
            "ground_truth_s_per_view_median": float(np.median(timings["ground_truth_s"])),
            "render_s": timings["render_s"],
            "ground_truth_s": timings["ground_truth_s"],
            **(
                {
                    "coarser_scales_s": timings["coarser_scales_s"],
                    "dolly_s": timings["dolly_s"],
                }
                if p.dolly is not None
                else {}
            ),
        },
        **({"multiscale": _multiscale_meta(p)} if p.dolly is not None else {}),
    }


def _multiscale_meta(p: PreparedScene) -> dict:
    return ms.meta_block(
        p.far, p.scene.camera.far_factor, p.scene.camera.radius, _dolly_seed(p.config)
    )


def _dolly_seed(config: RenderConfig) -> int:
    """One seed for every dolly frame, after the views' (``seed + views``)."""
    return config.seed + config.views


def camera_json(p: PreparedScene) -> dict:
    """The true camera: the recorded one (with its distortion) and its undistorted pinhole."""

    def intrinsics(c: Pinhole) -> dict:
        return {"fl_x": c.fl_x, "fl_y": c.fl_y, "cx": c.cx, "cy": c.cy, "w": c.w, "h": c.h}

    d = p.cam.distortion
    return {
        "model": "PINHOLE" if d.is_identity else "OPENCV",
        **intrinsics(p.cam),
        **d.as_json(),
        "undistorted_pinhole": intrinsics(p.cam.undistorted),
        "film": {**intrinsics(p.film), "resampled": "2 x 2 bilinear lookups per pixel"}
        if p.film
        else None,
    }


def render_dataset(
    prepared: PreparedScene,
    out_dir: str | Path,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    allow_large: bool = False,
) -> SynthResult:
    """Render ``prepared`` into ``out_dir`` atomically (see module docstring for the layout).

    Refuses, before writing anything, a render estimated not to fit in memory (unless
    ``allow_large``; :class:`~pipeline.core.machine.ResourceError`), an ``out_dir`` another process
    is writing (:class:`~pipeline.core.fsutil.LockedError`) and one that holds something else
    (:class:`OutputDirError`, unless ``force``) or is a file (:class:`OutputPathError`).
    """
    out_dir, p = Path(out_dir), prepared
    skipped = SynthResult(out_dir, True, len(p.poses), "", 0.0, 0.0, p.splits)
    if check_output_dir(out_dir, p.fingerprint, force):
        # nothing to render: no memory check, no lock
        log.info("%s is up to date (fingerprint %s)", out_dir, p.fingerprint)
        return skipped
    check_render_memory(p.config, allow=allow_large)
    with directory_lock(out_dir, "synth dataset"):
        if check_output_dir(out_dir, p.fingerprint, force):
            # again: another writer may have finished meanwhile
            return skipped
        return _render_into(p, out_dir, progress)


def _render_into(p: PreparedScene, out_dir: Path, progress) -> SynthResult:
    """Render every view into a staging directory renamed onto ``out_dir`` (the caller holds its
    lock)."""
    t_start = time.perf_counter()
    with atomic_directory(out_dir) as tmp:
        # a foreign layout: render into a subdirectory, convert, then drop it
        work = tmp if p.config.layout == "nerflab" else tmp / ".nerflab-render"
        for sub in ("images", "images_white", "exr", "depth", "masks", "meshes"):
            (work / sub).mkdir(parents=True)
        renderer = make_renderer(p, work / "meshes")
        load_s = time.perf_counter() - t_start
        done = [0]

        def tick() -> None:  # one image rendered
            done[0] += 1
            if progress:
                progress(done[0], p.renders)

        frames, timings = render_views(p, renderer, work, tick)
        if p.dolly is not None:
            timings["dolly_s"] = ms.render_dolly(
                renderer, p.dolly, work, _dolly_seed(p.config), tick
            )
            write_json_atomic(work / ms.DOLLY_FILE, ms.dolly_json(p.dolly, p.cam))
        depth_unit = write_depth_pngs(work, frames)
        write_json_atomic(work / "transforms.json", transforms_json(p, frames, depth_unit))
        total = time.perf_counter() - t_start
        write_json_atomic(
            work / "meta.json",
            meta_json(p, renderer.variant, {**timings, "total_s": total, "scene_load_s": load_s}),
        )
        if work != tmp:
            write_layout(p.config.layout, work, tmp, p.fingerprint, p.config.jpeg_quality)
            if work.exists():
                shutil.rmtree(work)
    n = len(p.poses)
    return SynthResult(out_dir, False, n, renderer.variant, total, total / n, p.splits)


def _frame_entry(name: str, pose: np.ndarray, index: int, splits: dict) -> dict:
    split = next((k for k, v in splits.items() if index in v), "train")
    return {
        "file_path": f"images/{name}.png",
        "transform_matrix": np.asarray(pose).tolist(),
        "depth_file_path": f"depth/{name}.png",
        "depth_npy_path": f"depth/{name}.npy",
        "mask_path": f"masks/{name}.png",
        "exr_file_path": f"exr/{name}.exr",
        "white_file_path": f"images_white/{name}.png",
        "split": split,
    }


def synthesize(
    scene: str | SceneSpec,
    out_dir: str | Path,
    config: RenderConfig = RenderConfig(),
    force: bool = False,
    progress=None,
    allow_large: bool = False,
) -> SynthResult:
    """Prepare (validate) and render in one call."""
    return render_dataset(
        prepare(scene, config), out_dir, force=force, progress=progress, allow_large=allow_large
    )
