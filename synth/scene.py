"""Declarative scene descriptions: frozen dataclasses, parsed from TOML/YAML files or built in code.

A scene file mirrors :class:`SceneSpec` field for field; unknown keys are errors (a misspelt key
silently ignored would render the wrong scene), and so is a number that is not finite, out of its
range or of the wrong length (:func:`check_scene_numbers`). Example (TOML)::

    name = "bunny"
    [[meshes]]
    file = "bunny.obj"          # any format trimesh reads; relative to the scene file
    material = "fur"
    rotate_deg = [90, 0, 0]     # XYZ Euler angles, applied before translate
    scale = 2.0
    [materials.fur]
    type = "diffuse"
    texture = { kind = "dead_leaves", seed = 1 }
    [lighting]
    environment = { type = "constant", radiance = 0.8 }
    lights = [{ type = "directional", direction = [-1, -1, -2], irradiance = 2.5 }]
    [camera]
    rig = "hemisphere"
    radius = 3.5
    fov_deg = 40.0

World frame: right-handed, +Z up (see :mod:`pipeline.core.conventions`).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser from PyPI
    import tomli as tomllib

from pipeline.core.errors import NerflabError
from pipeline.core.parse import dataclass_from_dict
from synth.artefacts import CaptureSpec  # absolute: the module is also loaded on its own (a test)

Vec3 = tuple[float, float, float]


class SceneError(NerflabError, ValueError):
    """A scene description is invalid; the message names the file and the problem."""


@dataclass(frozen=True)
class TextureSpec:
    kind: Literal["dead_leaves", "checker", "image"] = "dead_leaves"
    seed: int = 0  # procedural textures: random seed
    width: int = 2048  # procedural textures: texels along u
    height: int = 1024  # procedural textures: texels along v
    min_radius: float = 4.0  # dead leaves: smallest disc radius in texels
    max_radius: float = 80.0  # dead leaves: largest disc radius in texels
    tiles: int = 16  # checker: squares along u
    # checker: two linear RGB colours; dead leaves: palette (empty: random)
    colors: tuple[Vec3, ...] = ()
    file: str = ""  # image: path (relative to the scene file); 8-bit images are decoded as sRGB
    # the texture tiles this many times across the UV square (a large ground plane)
    repeat: float = 1.0


@dataclass(frozen=True)
class MaterialSpec:
    type: Literal["diffuse", "plastic", "conductor", "emitter"] = "diffuse"
    color: Vec3 = (0.5, 0.5, 0.5)  # linear RGB reflectance (diffuse/plastic base) when no texture
    texture: TextureSpec | None = None  # diffuse/plastic base colour texture
    roughness: float = 0.1  # plastic/conductor: GGX alpha (0 < alpha <= 1)
    ior: float = 1.49  # plastic: interior index of refraction
    conductor: str = "Al"  # conductor: Mitsuba material preset name (Al, Au, Cu, Ag, ...)
    radiance: float | Vec3 = 5.0  # emitter: emitted radiance

    @property
    def view_dependent(self) -> bool:
        """True when the material's appearance changes with the viewing direction."""
        return self.type in ("plastic", "conductor")


@dataclass(frozen=True)
class MeshSpec:
    material: str  # key into SceneSpec.materials
    file: str = ""  # mesh file (OBJ, PLY, GLB/GLTF, STL, ...), relative to the scene file
    shape: Literal["", "sphere", "blob", "torus", "box", "plane"] = ""  # built-in procedural shape
    shape_seed: int = 0  # blob: seed of the low-frequency displacement
    name: str = ""  # label (defaults to the file stem or shape)
    translate: Vec3 = (0.0, 0.0, 0.0)
    rotate_deg: Vec3 = (0.0, 0.0, 0.0)  # XYZ Euler angles in degrees, applied before translate
    scale: float | Vec3 = 1.0
    # background: ground, walls (outside the aabb and masks)
    role: Literal["object", "background"] = "object"


@dataclass(frozen=True)
class EnvironmentSpec:
    type: Literal["constant", "sky", "envmap"] = "constant"
    radiance: float | Vec3 = 1.0  # constant: radiance; sky/envmap: scale factor
    file: str = ""  # envmap: lat-long HDR/EXR image, relative to the scene file
    # envmap without a file: a procedural lat-long map (row 0 = zenith)
    texture: TextureSpec | None = None
    sun_elevation_deg: float = 45.0  # sky: elevation of the bright region
    sun_azimuth_deg: float = 30.0  # sky: azimuth of the bright region


@dataclass(frozen=True)
class LightSpec:
    type: Literal["directional", "point"] = "directional"
    direction: Vec3 = (-1.0, -1.0, -2.0)  # directional: direction the light travels
    irradiance: float | Vec3 = 2.0  # directional: irradiance
    position: Vec3 = (0.0, 0.0, 3.0)  # point: position
    intensity: float | Vec3 = 10.0  # point: radiant intensity


@dataclass(frozen=True)
class LightingSpec:
    environment: EnvironmentSpec = EnvironmentSpec()
    lights: tuple[LightSpec, ...] = ()


@dataclass(frozen=True)
class BackgroundSpec:
    visible: bool = False  # False: transparent background (alpha = 0); True: environment visible


@dataclass(frozen=True)
class CameraSpec:
    rig: Literal["sphere", "hemisphere", "orbit", "spiral"] = "hemisphere"
    sampling: Literal["fibonacci", "stratified"] = "fibonacci"  # sphere/hemisphere rigs
    radius: float = 3.5  # distance from the target
    fov_deg: float = 40.0  # horizontal field of view
    target: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 0.0, 1.0)
    min_elevation_deg: float = 5.0  # hemisphere: lowest camera elevation above the target
    elevation_deg: float = 30.0  # orbit: elevation; spiral: mean elevation
    spiral_turns: float = 2.0  # spiral: turns over the sequence
    spiral_amplitude_deg: float = 20.0  # spiral: elevation swing
    # how many views the scene is rendered with unless asked otherwise (None: the renderer's
    # default, synth.dataset.RenderConfig.views); the resolved count is the render config's
    views: int | None = None
    # the multi-scale benchmark (docs/synth.md#multi-scale-benchmark) unless the CLI says
    # otherwise: every view at 1, 1/2, 1/4, 1/8 resolution, views on a near and a far sphere, a
    # dolly; the resolved setting is the render config's
    multiscale: bool = False
    # multi-scale: the far sphere's radius in multiples of ``radius`` (odd views stand there)
    far_factor: float = 2.0


@dataclass(frozen=True)
class SplitSpec:
    val: float = 0.1  # fraction of views for validation
    test: float = 0.2  # fraction of views held out for testing; the rest train
    # spread: the fractions above, spread over the rig; every_8th: the rule the stages apply to a
    # bare folder (view i tests when i % 8 == 0, validates when i % 8 == 1), so truth and recovery
    # agree
    rule: Literal["spread", "every_8th"] = "spread"


@dataclass(frozen=True)
class SceneSpec:
    name: str
    meshes: tuple[MeshSpec, ...]
    materials: dict[str, MaterialSpec]
    lighting: LightingSpec = LightingSpec()
    background: BackgroundSpec = BackgroundSpec()
    camera: CameraSpec = CameraSpec()
    splits: SplitSpec = SplitSpec()
    # the camera's artefacts this scene is captured with (CLI flags override)
    capture: CaptureSpec = CaptureSpec()
    # the dataset layout this scene is written in unless the CLI names one ("" = nerflab)
    layout: str = ""
    jpeg_quality: int | None = None  # ... and its JPEG quality (images/capture layouts)
    base_dir: str = ""  # directory relative paths are resolved against (set by the loader)

    @property
    def object_meshes(self) -> list[int]:
        """Indices of the meshes that are the scene's subject (the aabb, masks and depth scores)."""
        return [i for i, m in enumerate(self.meshes) if m.role == "object"]

    @property
    def view_dependent_materials(self) -> list[str]:
        used = {m.material for m in self.meshes}
        return sorted(k for k, m in self.materials.items() if k in used and m.view_dependent)

    def resolve(self, path: str) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path(self.base_dir or ".") / p

    def validate(self, where: str = "") -> None:
        """Check cross-references and values; raise :class:`SceneError` naming ``where``.

        Every number is checked first (:func:`check_scene_numbers`: finite, in its range, the right
        length), naming ``where``, the key path and the allowed range."""
        w = where or f"scene {self.name!r}"
        check_scene_numbers(self, w)
        if not self.meshes:
            raise SceneError(f"{w}: the scene has no meshes")
        for i, m in enumerate(self.meshes):
            if m.material not in self.materials:
                raise SceneError(
                    f"{w}: meshes[{i}] uses unknown material {m.material!r} "
                    f"(defined: {sorted(self.materials)})"
                )
            if bool(m.file) == bool(m.shape):
                raise SceneError(f"{w}: meshes[{i}] needs exactly one of 'file' or 'shape'")
        for k, mat in self.materials.items():
            if mat.texture is not None and mat.texture.kind == "image" and not mat.texture.file:
                raise SceneError(f"{w}: material {k!r}: image texture needs 'file'")
        s = self.splits
        if s.val < 0 or s.test < 0 or s.val + s.test >= 1.0:
            raise SceneError(
                f"{w}: splits need val >= 0, test >= 0 and val + test < 1, got {s.val}, {s.test}"
            )
        env = self.lighting.environment
        if env.type == "envmap" and bool(env.file) == (env.texture is not None):
            raise SceneError(
                f"{w}: lighting.environment of type 'envmap' needs exactly one of "
                "'file' or 'texture'"
            )
        if not self.object_meshes:
            raise SceneError(
                f"{w}: every mesh has role 'background'; at least one must be the 'object'"
            )
        try:
            self.capture.validate()
        except NerflabError as e:
            raise SceneError(f"{w}: {e}") from e


# --------------------------------------------------------------------------------------------
# The numbers a scene may hold: finite, in range, of the right length

MAX_COORD = 1e6  # scene units: positions, offsets, the camera's distance (Mitsuba is float32)
MAX_RADIANCE = 1e6  # radiance, irradiance and intensity, linear units
MAX_TEXELS = 16384  # a texture's side
MAX_VIEWS = 100_000
MAX_SEED = 2**63 - 1
SCALE_RANGE = (1e-6, 1e6)  # |scale|; a negative scale mirrors
MAX_FAR_FACTOR = 100.0  # multi-scale far sphere: farther, the object covers a few pixels


def _text(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


@dataclass(frozen=True)
class Interval:
    """The numbers one key allows: finite, ``lo <= x <= hi`` (strictly at an open end)."""

    lo: float
    hi: float
    open_lo: bool = False
    open_hi: bool = False

    def holds(self, x: float) -> bool:
        """Whether ``x`` is finite and inside (an int of any size counts as finite)."""
        if not isinstance(x, int) and not math.isfinite(x):
            return False
        above = self.lo < x if self.open_lo else self.lo <= x
        return above and (x < self.hi if self.open_hi else x <= self.hi)

    def __str__(self) -> str:
        return (
            f"{'(' if self.open_lo else '['}{_text(self.lo)}, "
            f"{_text(self.hi)}{')' if self.open_hi else ']'}"
        )


COORD = Interval(-MAX_COORD, MAX_COORD)
RADIANCE = Interval(0.0, MAX_RADIANCE)
UNIT = Interval(0.0, 1.0)
DEGREES = Interval(-360.0, 360.0)
ELEVATION = Interval(-90.0, 90.0)
SEED = Interval(0, MAX_SEED)


def check_number(w: str, key: str, value, allowed: Interval) -> None:
    """Raise :class:`SceneError` unless ``value`` (a number, or every entry of a tuple) lies in
    ``allowed``; the message names ``w`` (the file), the key path (``meshes[0].translate[1]``),
    the value and the range."""
    entries = value if isinstance(value, tuple) else (value,)
    for i, v in enumerate(entries):
        if not allowed.holds(v):
            k = f"{key}[{i}]" if isinstance(value, tuple) else key
            kind = "a whole number" if isinstance(allowed.lo, int) else "a finite number"
            raise SceneError(
                f"{w}: {k} must be {kind} in {allowed}, got {_text(v)}; set it within that range"
            )


def check_direction(w: str, key: str, value: Vec3) -> None:
    """:func:`check_number` with :data:`COORD` on each entry, and not the zero vector."""
    check_number(w, key, value, COORD)
    if not any(value):
        raise SceneError(f"{w}: {key} is the zero vector, which has no direction; give a direction")


def check_scale(w: str, key: str, value: float | Vec3) -> None:
    """Each entry finite with ``|s|`` in :data:`SCALE_RANGE` (0 flattens the mesh; a sign mirrors
    it)."""
    lo, hi = SCALE_RANGE
    for i, v in enumerate(value if isinstance(value, tuple) else (value,)):
        if not (math.isfinite(v) and lo <= abs(v) <= hi):
            k = f"{key}[{i}]" if isinstance(value, tuple) else key
            raise SceneError(
                f"{w}: {k} must be a finite number with {lo:g} <= |{k}| <= {hi:g} (a negative one "
                f"mirrors the mesh), got {_text(v)}; set it within that range"
            )


def check_texture_numbers(w: str, key: str, t: TextureSpec) -> None:
    """The numbers of a texture at ``key`` (``materials.wood.texture``)."""
    check_number(w, f"{key}.seed", t.seed, SEED)
    for name in ("width", "height", "tiles"):
        check_number(w, f"{key}.{name}", getattr(t, name), Interval(1, MAX_TEXELS))
    check_number(w, f"{key}.min_radius", t.min_radius, Interval(1.0, float(MAX_TEXELS)))
    check_number(w, f"{key}.max_radius", t.max_radius, Interval(t.min_radius, float(MAX_TEXELS)))
    check_number(w, f"{key}.repeat", t.repeat, Interval(0.0, 1e4, open_lo=True))
    for i, c in enumerate(t.colors):
        check_number(w, f"{key}.colors[{i}]", c, UNIT)
    if t.kind == "checker" and len(t.colors) not in (0, 2):
        raise SceneError(
            f"{w}: {key}.colors of a checker texture must hold 2 colours (or none, for the "
            f"default pair), got {len(t.colors)}; give two colours"
        )


def check_material_numbers(w: str, key: str, m: MaterialSpec) -> None:
    """The numbers of the material at ``key`` (``materials.wood``)."""
    check_number(w, f"{key}.color", m.color, UNIT)
    check_number(w, f"{key}.roughness", m.roughness, Interval(0.0, 1.0, open_lo=True))
    check_number(w, f"{key}.ior", m.ior, Interval(1.0, 10.0))
    check_number(w, f"{key}.radiance", m.radiance, RADIANCE)
    if m.texture is not None:
        check_texture_numbers(w, f"{key}.texture", m.texture)


def check_mesh_numbers(w: str, key: str, m: MeshSpec) -> None:
    """The numbers of the mesh at ``key`` (``meshes[0]``)."""
    check_number(w, f"{key}.translate", m.translate, COORD)
    check_number(w, f"{key}.rotate_deg", m.rotate_deg, DEGREES)
    check_scale(w, f"{key}.scale", m.scale)
    check_number(w, f"{key}.shape_seed", m.shape_seed, SEED)


def check_lighting_numbers(w: str, lighting: LightingSpec) -> None:
    """The numbers of ``lighting``: the environment and every light."""
    env = lighting.environment
    check_number(w, "lighting.environment.radiance", env.radiance, RADIANCE)
    check_number(w, "lighting.environment.sun_elevation_deg", env.sun_elevation_deg, ELEVATION)
    check_number(w, "lighting.environment.sun_azimuth_deg", env.sun_azimuth_deg, DEGREES)
    if env.texture is not None:
        check_texture_numbers(w, "lighting.environment.texture", env.texture)
    for i, light in enumerate(lighting.lights):
        key = f"lighting.lights[{i}]"
        check_direction(w, f"{key}.direction", light.direction)
        check_number(w, f"{key}.irradiance", light.irradiance, RADIANCE)
        check_number(w, f"{key}.position", light.position, COORD)
        check_number(w, f"{key}.intensity", light.intensity, RADIANCE)


def check_camera_numbers(w: str, c: CameraSpec) -> None:
    """The numbers of the camera rig."""
    check_number(w, "camera.radius", c.radius, Interval(0.0, MAX_COORD, open_lo=True))
    check_number(w, "camera.fov_deg", c.fov_deg, Interval(0.0, 180.0, open_lo=True, open_hi=True))
    check_number(w, "camera.target", c.target, COORD)
    check_direction(w, "camera.up", c.up)
    check_number(
        w, "camera.min_elevation_deg", c.min_elevation_deg, Interval(-90.0, 90.0, open_hi=True)
    )
    check_number(w, "camera.elevation_deg", c.elevation_deg, ELEVATION)
    check_number(w, "camera.spiral_turns", c.spiral_turns, Interval(-1000.0, 1000.0))
    check_number(w, "camera.spiral_amplitude_deg", c.spiral_amplitude_deg, Interval(0.0, 90.0))
    if c.views is not None:
        check_number(w, "camera.views", c.views, Interval(1, MAX_VIEWS))
    check_number(w, "camera.far_factor", c.far_factor, Interval(1.0, MAX_FAR_FACTOR, open_lo=True))


def check_scene_numbers(scene: SceneSpec, w: str) -> None:
    """Every number of ``scene`` finite, in its range and of the right length (the camera, the
    lights, the meshes' transforms, the materials' colours and textures, the splits, the counts);
    raise :class:`SceneError` naming ``w``, the key path and the allowed range at the first that
    is not. The capture's numbers are :meth:`synth.artefacts.CaptureSpec.validate`'s."""
    check_camera_numbers(w, scene.camera)
    check_lighting_numbers(w, scene.lighting)
    for i, m in enumerate(scene.meshes):
        check_mesh_numbers(w, f"meshes[{i}]", m)
    for k, mat in scene.materials.items():
        check_material_numbers(w, f"materials.{k}", mat)
    check_number(w, "splits.val", scene.splits.val, Interval(0.0, 1.0, open_hi=True))
    check_number(w, "splits.test", scene.splits.test, Interval(0.0, 1.0, open_hi=True))
    if scene.jpeg_quality is not None:
        check_number(w, "jpeg_quality", scene.jpeg_quality, Interval(1, 100))


def scene_to_dict(scene: SceneSpec) -> dict:
    """Plain JSON-ready dict of a scene (the resolved scene written to meta.json)."""
    return dataclasses.asdict(scene)


def load_scene_file(path: str | Path) -> SceneSpec:
    """Parse a ``.toml``/``.yaml``/``.yml``/``.json`` scene file; errors name the file."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise SceneError(f"{where}: scene file not found")
    text_suffix = path.suffix.lower()
    try:
        raw = path.read_bytes()
        if text_suffix == ".toml":
            data = tomllib.loads(raw.decode())
        elif text_suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(raw.decode())
        elif text_suffix == ".json":
            import json

            data = json.loads(raw.decode())
        else:
            raise SceneError(
                f"{where}: unknown scene file type {text_suffix!r} (use .toml, .yaml or .json)"
            )
    except SceneError:
        raise
    except Exception as e:  # parse errors of any of the three formats
        raise SceneError(f"{where}: cannot parse: {e}") from e
    if not isinstance(data, dict):
        raise SceneError(f"{where}: the top level must be a table/mapping")
    data = dict(data)
    data.setdefault("name", path.stem)
    data["base_dir"] = str(path.resolve().parent)
    scene = dataclass_from_dict(SceneSpec, data, where, error=SceneError)
    scene.validate(where)
    return scene


# --------------------------------------------------------------------------------------------
# Built-in scenes, made by code (no downloads)

_KEY_LIGHT = LightSpec(type="directional", direction=(-0.6, -0.4, -1.0), irradiance=1.6)
_SOFT_ENV = EnvironmentSpec(type="constant", radiance=0.35)


def _default() -> SceneSpec:
    """Textured diffuse blob: fast to render, rich SfM features."""
    return SceneSpec(
        name="default",
        # Poles of the spherical UV map on the sides, where fewer hemisphere cameras see them.
        meshes=(
            MeshSpec(shape="blob", material="leaves", shape_seed=1, rotate_deg=(90.0, 0.0, 0.0)),
        ),
        materials={
            "leaves": MaterialSpec(type="diffuse", texture=TextureSpec(kind="dead_leaves", seed=1))
        },
        lighting=LightingSpec(environment=_SOFT_ENV, lights=(_KEY_LIGHT,)),
    )


def _glossy() -> SceneSpec:
    """Textured glossy plastic torus plus a rough metal sphere under a sky: view-dependent."""
    return SceneSpec(
        name="glossy",
        meshes=(
            MeshSpec(shape="torus", material="lacquer", rotate_deg=(60.0, 0.0, 20.0)),
            MeshSpec(shape="sphere", material="metal", scale=0.35),
        ),
        materials={
            "lacquer": MaterialSpec(
                type="plastic", roughness=0.08, texture=TextureSpec(kind="dead_leaves", seed=2)
            ),
            "metal": MaterialSpec(type="conductor", conductor="Al", roughness=0.15),
        },
        lighting=LightingSpec(
            environment=EnvironmentSpec(type="sky", radiance=0.5), lights=(_KEY_LIGHT,)
        ),
    )


def _multi() -> SceneSpec:
    """Three textured objects close together so that they occlude one another."""
    return SceneSpec(
        name="multi",
        meshes=(
            MeshSpec(shape="sphere", material="a", scale=0.45, translate=(-0.45, 0.0, 0.0)),
            MeshSpec(
                shape="box",
                material="b",
                scale=0.4,
                translate=(0.45, 0.25, -0.1),
                rotate_deg=(0, 0, 30),
            ),
            MeshSpec(
                shape="torus",
                material="c",
                scale=0.45,
                translate=(0.1, -0.45, 0.2),
                rotate_deg=(70, 0, 0),
            ),
        ),
        materials={
            "a": MaterialSpec(texture=TextureSpec(kind="dead_leaves", seed=3)),
            "b": MaterialSpec(texture=TextureSpec(kind="dead_leaves", seed=4)),
            "c": MaterialSpec(
                type="plastic", roughness=0.2, texture=TextureSpec(kind="dead_leaves", seed=5)
            ),
        },
        lighting=LightingSpec(environment=_SOFT_ENV, lights=(_KEY_LIGHT,)),
    )


def _untextured() -> SceneSpec:
    """Plain grey diffuse blob, untextured: SfM finds almost no features (a known failure case)."""
    return SceneSpec(
        name="untextured",
        meshes=(
            MeshSpec(shape="blob", material="grey", shape_seed=1, rotate_deg=(90.0, 0.0, 0.0)),
        ),
        materials={"grey": MaterialSpec(type="diffuse", color=(0.6, 0.6, 0.6))},
        lighting=LightingSpec(environment=_SOFT_ENV, lights=(_KEY_LIGHT,)),
    )


def _sphere() -> SceneSpec:
    """Unit-radius textured sphere at the origin: an analytic shape for cross-renderer checks."""
    return SceneSpec(
        name="sphere",
        meshes=(MeshSpec(shape="sphere", material="leaves"),),
        materials={"leaves": MaterialSpec(texture=TextureSpec(kind="dead_leaves", seed=6))},
        lighting=LightingSpec(environment=_SOFT_ENV, lights=(_KEY_LIGHT,)),
    )


def _env_visible() -> SceneSpec:
    """The default blob with the sky visible behind it (no transparent background)."""
    base = _default()
    return dataclasses.replace(
        base,
        name="env_visible",
        background=BackgroundSpec(visible=True),
        lighting=LightingSpec(environment=EnvironmentSpec(type="sky"), lights=(_KEY_LIGHT,)),
    )


def _capture() -> SceneSpec:
    """A phone-like capture: the textured blob on a textured ground under a visible textured sky,
    48 views walked around it, lens distortion, exposure and white-balance drift, sensor noise, a
    little motion blur and defocus, JPEG 90; written as a bare folder of JPGs with the truth
    apart."""
    return SceneSpec(
        name="capture",
        meshes=(
            MeshSpec(
                shape="blob",
                material="leaves",
                shape_seed=1,
                rotate_deg=(90.0, 0.0, 0.0),
                translate=(0.0, 0.0, 0.0),
            ),
            MeshSpec(
                shape="plane",
                material="ground",
                scale=(12.0, 12.0, 1.0),
                translate=(0.0, 0.0, -0.85),
                name="ground",
                role="background",
            ),
        ),
        materials={
            "leaves": MaterialSpec(type="diffuse", texture=TextureSpec(kind="dead_leaves", seed=1)),
            "ground": MaterialSpec(
                type="diffuse",
                texture=TextureSpec(
                    kind="dead_leaves",
                    seed=7,
                    repeat=6.0,
                    colors=(
                        (0.35, 0.3, 0.22),
                        (0.12, 0.1, 0.08),
                        (0.55, 0.5, 0.42),
                        (0.25, 0.3, 0.15),
                    ),
                ),
            ),
        },
        lighting=LightingSpec(
            environment=EnvironmentSpec(
                type="envmap",
                radiance=0.8,
                texture=TextureSpec(
                    kind="dead_leaves",
                    seed=8,
                    min_radius=3.0,
                    max_radius=40.0,
                    colors=(
                        (0.55, 0.65, 0.85),
                        (0.8, 0.82, 0.9),
                        (0.3, 0.4, 0.6),
                        (0.9, 0.85, 0.7),
                    ),
                ),
            ),
            lights=(_KEY_LIGHT,),
        ),
        background=BackgroundSpec(visible=True),
        camera=CameraSpec(
            rig="spiral",
            radius=3.2,
            fov_deg=55.0,
            elevation_deg=22.0,
            spiral_turns=1.0,
            spiral_amplitude_deg=8.0,
            target=(0.0, 0.0, -0.2),
            views=48,
        ),
        splits=SplitSpec(rule="every_8th"),
        capture=CaptureSpec(
            exposure_stops=0.4,
            white_balance=0.04,
            noise_shot=2e-4,
            noise_read=2e-3,
            distortion=(-0.08, 0.012, 0.0005, -0.0004),
            motion_blur_px=0.6,
            blurry_views=0.0,
            aperture_radius=0.01,
        ),
        layout="capture",
        jpeg_quality=90,
    )


def _textured() -> SceneSpec:
    """The capture scene textured everywhere: the torus on a ground of fine texture (24 repeats)
    under a sky of small blotches, every capture artefact; JPGs with the truth apart."""
    base = _capture()
    ground = base.materials["ground"]
    sky = base.lighting.environment
    return dataclasses.replace(
        base,
        name="textured",
        meshes=(dataclasses.replace(base.meshes[0], shape="torus"), *base.meshes[1:]),
        materials={
            **base.materials,
            "ground": dataclasses.replace(
                ground, texture=dataclasses.replace(ground.texture, repeat=24.0)
            ),
        },
        lighting=dataclasses.replace(
            base.lighting,
            environment=dataclasses.replace(
                sky, texture=dataclasses.replace(sky.texture, min_radius=1.0, max_radius=12.0)
            ),
        ),
    )


BUILTIN_SCENES = {
    "default": _default,
    "glossy": _glossy,
    "multi": _multi,
    "untextured": _untextured,
    "sphere": _sphere,
    "env_visible": _env_visible,
    "capture": _capture,
    "textured": _textured,
}


def get_scene(name_or_file: str) -> SceneSpec:
    """A built-in scene by name, or a scene file by path."""
    if name_or_file in BUILTIN_SCENES:
        scene = BUILTIN_SCENES[name_or_file]()
        scene.validate()
        return scene
    p = Path(name_or_file)
    if p.suffix.lower() in (".toml", ".yaml", ".yml", ".json") or p.exists():
        return load_scene_file(p)
    raise SceneError(
        f"unknown scene {name_or_file!r}: not a built-in ({', '.join(BUILTIN_SCENES)}) "
        "and not a scene file"
    )
