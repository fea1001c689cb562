"""A live web viewer of a run (``nerflab view RUN``: :func:`open_run_viewer`) or of training
(``nerflab train --view``: :class:`TrainingFeed`), on viser (:class:`FieldViewer`).

The only module that imports ``viser`` (lazily: the rest of nerflab runs without it). The page, on
``http://127.0.0.1:PORT`` (localhost only), shows the training cameras as frusta (click one, or
pick it in the "camera" list, to look through it), the sparse points where the dataset has them
(:func:`dataset_sparse_points`), the run's box (AABB) as 12 edges, and the field rendered from the
browser's camera as the scene's background image, with its z-depth so frusta, points and box are
hidden behind surfaces.

Rendering keeps the page interactive on 2 cores: while the camera moves each frame is rendered at
:attr:`ViewerConfig.moving_side` pixels (longest side), or fewer (down to :data:`MIN_MOVING_SIDE`)
while such frames take longer than :attr:`ViewerConfig.moving_budget_s`; once it has been still for
:attr:`ViewerConfig.settle_s` the view is refined through :attr:`ViewerConfig.refine_sides`, each
render abandoned between row blocks as soon as the camera moves again. One render thread serves
every connected browser in turn.

Cameras: viser gives a browser's camera as ``wxyz`` and ``position`` of ``world_from_cam`` in OpenCV
axes (+X right, +Y down, +Z forward) with a vertical field of view; :func:`pose_from_viser` turns it
into nerflab's OpenGL ``world_from_cam`` (``pipeline.core.conventions.opengl_from_opencv``).

Training (:class:`TrainingFeed`): the trainer calls the feed after every step from its own thread;
at most every :attr:`TrainingFeed.every_s` seconds the feed copies the model (``copy.deepcopy``, in
the training thread, between steps, so the copy is never half-updated) and hands the copy to the
viewer. The render thread only ever reads copies: training is never touched by the viewer.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from nerf.components.rays import pixel_radii, render_image_rays, view_rays
from nerf.config import DataConfig
from nerf.data.loader import load_dataset
from nerf.export.camera_paths import orbit_poses
from nerf.export.images import PathFrame
from nerf.inference import masked_z_depth, open_run
from nerf.types import SceneBox
from pipeline.core.colmap_io import qvec_from_rotation as quaternion_from_matrix
from pipeline.core.colmap_io import rotation_from_qvec as matrix_from_quaternion
from pipeline.core.conventions import Pinhole, opencv_from_opengl, opengl_from_opencv
from pipeline.core.errors import NerflabError
from pipeline.core.imageio import srgb_from_linear

log = logging.getLogger(__name__)

# the page opens this many times farther from the box centre than the training cameras ...
INITIAL_BACKOFF = 1.8
# ... one 16th of a turn from the first camera's azimuth (so its frustum hides nothing)
INITIAL_ORBIT_STEPS = 16
MIN_MOVING_SIDE = 16
# the depth given to pixels without a surface (viser composites up to ~167)
NO_SURFACE_DEPTH = 100.0


class ViewerError(NerflabError, RuntimeError):
    """The viewer cannot start (viser missing, a run or dataset that cannot be shown)."""


@dataclass(frozen=True)
class ViewerConfig:
    """How the viewer serves and renders."""

    port: int = 8080  # the first port tried (the next free one is taken when busy; 0: any free)
    host: str = "127.0.0.1"  # localhost only
    # pixels (longest side) of the frames rendered while the camera moves, at most
    moving_side: int = 48
    # ... made smaller (down to MIN_MOVING_SIDE) while such a frame takes longer
    moving_budget_s: float = 0.1
    refine_sides: tuple[int, ...] = (96, 192)  # then these, in turn, once the camera is still
    settle_s: float = 0.25  # the camera counts as still after this many seconds without a change
    jpeg_quality: int = 85  # the frames are sent as JPEG


# --------------------------------------------------------------------------------------------
# Pure parts: cameras, points, the box


def pose_from_viser(wxyz, position) -> np.ndarray:
    """``[4, 4]`` OpenGL ``world_from_cam`` of a viser camera (OpenCV ``world_from_cam`` as
    ``wxyz``, ``position``)."""
    m = np.eye(4)
    m[:3, :3] = matrix_from_quaternion(wxyz)
    m[:3, 3] = np.asarray(position, np.float64)
    return opengl_from_opencv(m)


def viser_from_pose(world_from_cam_gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz [4], position [3])`` of the OpenCV ``world_from_cam`` viser wants, from an OpenGL
    pose."""
    cv = opencv_from_opengl(np.asarray(world_from_cam_gl, np.float64))
    return quaternion_from_matrix(cv[:3, :3]), cv[:3, 3].copy()


def viewer_camera(fov_y: float, aspect: float, side: int) -> Pinhole:
    """The pinhole of a browser view: vertical field of view ``fov_y`` (radians),
    ``aspect = w / h``, longest side ``side`` pixels, square pixels, principal point at the
    centre."""
    if not (0 < fov_y < math.pi) or not aspect > 0:
        raise ValueError(
            f"a view needs 0 < fov_y < pi and aspect > 0; got fov_y={fov_y}, aspect={aspect}"
        )
    w, h = (
        (side, max(1, round(side / aspect)))
        if aspect >= 1
        else (max(1, round(side * aspect)), side)
    )
    fl = (h / 2) / math.tan(fov_y / 2)
    return Pinhole(fl, fl, w / 2, h / 2, int(w), int(h))


def box_segments(lo, hi) -> np.ndarray:
    """``[12, 2, 3]`` the edges of the axis-aligned box ``[lo, hi]``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array(
        [[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)]
    )  # bit a: hi on axis a
    edges = [(k, k | (1 << a)) for k in range(8) for a in range(3) if not (k >> a) & 1]
    return np.stack([corners[[i, j]] for i, j in edges])


class Points(NamedTuple):
    xyz: np.ndarray  # [n, 3] in the dataset's frame
    rgb: np.ndarray  # [n, 3] uint8
    source: str  # where they came from


def _read_colmap_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz [n, 3], rgb [n, 3] uint8)`` of a COLMAP ``points3D.txt``."""
    rows = [
        ln.split()[1:7]
        for ln in path.read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    a = np.array(rows, np.float64).reshape(-1, 6)
    return a[:, :3], a[:, 3:].astype(np.uint8)


def _read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    cloud = trimesh.load(path, process=False)
    xyz = np.asarray(cloud.vertices, np.float64)
    colours = getattr(getattr(cloud, "visual", None), "vertex_colors", None)
    rgb = (
        np.asarray(colours)[:, :3].astype(np.uint8)
        if colours is not None and len(colours) == len(xyz)
        else np.full((len(xyz), 3), 200, np.uint8)
    )
    return xyz, rgb


def dataset_sparse_points(data_dir: str | Path) -> Points | None:
    """The dataset's sparse points in its own frame, or None where it has none.

    ``ply_file_path`` in transforms.json (nerfstudio's key) wins, in nerfstudio's frame for it: the
    poses' frame before ``applied_scale`` (as ns-process-data writes it and nerfstudio's parser
    reads it), so ``x = applied_scale * p``; else the pose stage's
    ``colmap/sparse/0/text/points3D.txt``, in COLMAP's frame, mapped by
    ``x = applied_scale * (applied_transform @ [p, 1])`` (the normalisation the poses had).
    """
    import json

    root = Path(data_dir)
    try:
        t = json.loads((root / "transforms.json").read_text())
    except (OSError, ValueError):
        return None
    if t.get("ply_file_path") and (root / t["ply_file_path"]).is_file():
        xyz, rgb = _read_ply_points(root / t["ply_file_path"])
        return Points(float(t.get("applied_scale", 1.0)) * xyz, rgb, str(root / t["ply_file_path"]))
    txt = root / "colmap" / "sparse" / "0" / "text" / "points3D.txt"
    if not txt.is_file() or "applied_transform" not in t:
        return None
    xyz, rgb = _read_colmap_points_txt(txt)
    transform = np.asarray(t["applied_transform"], np.float64)[:3]
    xyz = float(t.get("applied_scale", 1.0)) * (xyz @ transform[:, :3].T + transform[:, 3])
    return Points(xyz, rgb, str(txt))


@dataclass(frozen=True)
class ViewerScene:
    """What the viewer draws besides the field."""

    names: list[str]  # training view names
    poses: np.ndarray  # [n, 4, 4] OpenGL world_from_cam of the training cameras
    cams: list[Pinhole]  # their intrinsics
    box: SceneBox  # the run's box
    points: Points | None  # sparse points (None: the dataset has none)


def scene_from_dataset(
    data_dir: str | Path, data_cfg: DataConfig, box: SceneBox | None = None
) -> ViewerScene:
    """The training cameras and sparse points of ``data_dir`` (loaded as ``data_cfg`` says) and
    ``box`` (None: the box the dataset gives, as a new run would start in)."""
    data = load_dataset(data_dir, data_cfg, splits=("train",))
    train = data.splits["train"]
    return ViewerScene(
        [Path(n).stem for n in train.names],
        train.poses,
        list(train.cams),
        box or data.box,
        dataset_sparse_points(data_dir),
    )


# --------------------------------------------------------------------------------------------
# Rendering a browser's view, abandoned when the camera moves


def render_view_blocks(
    model: torch.nn.Module,
    pose: np.ndarray,
    cam: Pinhole,
    chunk: int,
    autocast: Callable | None,
    abandon: Callable[[], bool] = lambda: False,
) -> PathFrame | None:
    """``pose``, ``cam`` rendered in blocks of rows of about ``chunk`` rays; None as soon as
    ``abandon()`` is true between two blocks. The frame's depth is the z-depth (0 without a
    surface)."""
    t0 = time.perf_counter()
    o, d = view_rays(pose, cam)
    radii = torch.from_numpy(pixel_radii(cam))  # [h, w]: footprints follow the zoom
    dev = model.background.device
    rows = max(1, chunk // cam.w)
    parts = []
    for r0 in range(0, cam.h, rows):
        if abandon():
            return None
        parts.append(
            render_image_rays(
                model,
                o[r0 : r0 + rows].to(dev),
                d[r0 : r0 + rows].to(dev),
                chunk,
                autocast,
                radii[r0 : r0 + rows].to(dev),
            )
        )
    rgb = torch.cat([p["rgb"] for p in parts]).cpu().numpy()
    acc = torch.cat([p["opacity"] for p in parts]).cpu().numpy()
    z = masked_z_depth(torch.cat([p["depth"] for p in parts]).cpu().numpy(), acc, cam)
    return PathFrame(rgb, acc, z, time.perf_counter() - t0)


@dataclass
class _ClientState:
    key: tuple | None = None  # the camera (and model version) last rendered
    level: int = -1  # index into the view sizes last rendered for key (0: moving)
    changed: float = 0.0  # when key last changed


@dataclass
class ViewerStats:
    """What the viewer has done (read by the tests and shown in the page)."""

    frames: int = 0  # frames sent
    abandoned: int = 0  # refinements dropped because the camera moved
    last_side: int = 0
    last_seconds: float = 0.0
    moving_seconds: list[float] = field(default_factory=list)  # render times at the moving size


class FieldViewer:
    """The viser server, the scene and the render thread (module docstring). ``model`` may be None
    at first (training: :meth:`set_model` hands over copies)."""

    def __init__(
        self,
        scene: ViewerScene,
        model: torch.nn.Module | None,
        chunk: int,
        autocast: Callable | None,
        cfg: ViewerConfig = ViewerConfig(),
        title: str = "nerflab",
    ):
        try:
            import viser
        except ImportError as e:
            raise ViewerError(
                "the viewer needs viser: pip install 'nerflab[view]' (or pip install viser)"
            ) from e
        self.scene, self.cfg, self.chunk, self.autocast = scene, cfg, chunk, autocast
        self._model, self._version, self.step = model, 0, None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._clients: dict[int, _ClientState] = {}
        self._moving_side = float(cfg.moving_side)
        self.stats = ViewerStats()
        self.server = viser.ViserServer(host=cfg.host, port=cfg.port, label=title, verbose=False)
        self._up = np.asarray(scene.poses[:, :3, 1].mean(0))
        self._up /= max(np.linalg.norm(self._up), 1e-12)
        self.server.scene.set_up_direction(tuple(self._up))
        # sizes (frusta, points, lines) follow the cameras' distance from the box centre, not the
        # box: a box of contracted space can be far larger than the ring of cameras
        rel = scene.poses[:, :3, 3] - scene.box.centre.numpy()
        self.camera_distance = float(np.median(np.linalg.norm(rel, axis=1))) if len(rel) else 1.0
        self.frusta = [self._add_frustum(k) for k in range(len(scene.poses))]
        self.points = None
        if scene.points is not None and len(scene.points.xyz):
            size = 0.005 * self.camera_distance
            self.points = self.server.scene.add_point_cloud(
                "/points", scene.points.xyz.astype(np.float32), scene.points.rgb, point_size=size
            )
        self._box_drawn = None
        self._draw_box(scene.box)
        self._add_gui()
        if len(
            scene.poses
        ):  # outside the ring of training cameras, at their mean height, so that they are in view
            centre = scene.box.centre.numpy()
            start = orbit_poses(scene.poses, centre, INITIAL_ORBIT_STEPS)[1][
                :3, 3
            ]  # beside the first camera
            self.server.initial_camera.position = tuple(centre + INITIAL_BACKOFF * (start - centre))
            self.server.initial_camera.look_at = tuple(centre)
            self.server.initial_camera.up = tuple(self._up)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda c: self._clients.pop(c.client_id, None))
        self._thread = threading.Thread(target=self._render_loop, name="viewer-render", daemon=True)
        self._thread.start()

    # -- the scene --------------------------------------------------------------------------

    @property
    def url(self) -> str:
        return f"http://{self.cfg.host}:{self.server.get_port()}"

    def _add_frustum(self, k: int):
        cam, pose = self.scene.cams[k], self.scene.poses[k]
        wxyz, position = viser_from_pose(pose)
        scale = 0.1 * self.camera_distance
        handle = self.server.scene.add_camera_frustum(
            f"/cameras/{k:04d}_{self.scene.names[k]}",
            fov=2 * math.atan(cam.h / (2 * cam.fl_y)),
            aspect=cam.w / cam.h,
            scale=scale,
            thickness=scale * 0.05,
            color=(40, 110, 220),
            wxyz=wxyz,
            position=position,
        )
        handle.on_click(lambda event, k=k: self.look_through(event.client, k))
        return handle

    def _draw_box(self, box: SceneBox) -> None:
        if self._box_drawn == box:
            return
        self.server.scene.add_line_segments(
            "/box",
            box_segments(box.lo, box.hi).astype(np.float32),
            (230, 160, 20),
            thickness=0.004 * self.camera_distance,
        )
        self._box_drawn = box

    def _add_gui(self) -> None:
        gui = self.server.gui
        self.camera_list = gui.add_dropdown(
            "camera", ["(free)"] + self.scene.names, initial_value="(free)"
        )

        @self.camera_list.on_update
        def _(event) -> None:
            if event.client is not None and self.camera_list.value in self.scene.names:
                self.look_through(event.client, self.scene.names.index(self.camera_list.value))

        self.status = gui.add_markdown(self._status_text())

    def _status_text(self) -> str:
        s = self.stats
        step = f"step {self.step}" if self.step is not None else "trained run"
        pts = (
            f"{len(self.scene.points.xyz)} sparse points"
            if self.scene.points is not None
            else "no sparse points"
        )
        return (
            f"**{step}** · {len(self.frusta)} cameras · {pts}  \n"
            f"last frame {s.last_side} px in {s.last_seconds:.2f} s · {s.frames} frames"
        )

    def look_through(self, client, k: int) -> None:
        """Move ``client``'s camera onto training camera ``k`` (its pose and vertical field of
        view)."""
        wxyz, position = viser_from_pose(self.scene.poses[k])
        cam = self.scene.cams[k]
        with client.atomic():
            client.camera.wxyz = wxyz
            client.camera.position = position
            client.camera.fov = 2 * math.atan(cam.h / (2 * cam.fl_y))

    # -- the model --------------------------------------------------------------------------

    def set_model(self, model: torch.nn.Module, step: int | None = None) -> None:
        """Show ``model`` from now on (the viewer keeps the reference: hand it a copy the caller
        will not change); redraws the box when the model's differs (training's box refit)."""
        with self._lock:
            self._model, self._version, self.step = model, self._version + 1, step
        box = getattr(model, "box", None)
        if isinstance(box, SceneBox):
            self._draw_box(box)
        self._wake.set()

    @property
    def model_version(self) -> int:
        return self._version

    # -- rendering --------------------------------------------------------------------------

    def _on_connect(self, client) -> None:
        self._clients[client.client_id] = _ClientState()
        client.camera.on_update(lambda _: self._wake.set())
        self._wake.set()

    def _camera_key(self, client) -> tuple | None:
        cam = client.camera
        if cam.fov <= 0 or cam.aspect <= 0:
            return None  # no camera message from the browser yet
        return (
            tuple(np.round(cam.position, 6)),
            tuple(np.round(cam.wxyz, 6)),
            round(float(cam.fov), 6),
            round(float(cam.aspect), 4),
            self._version,
        )

    def _sides(self) -> tuple[int, ...]:
        return (int(round(self._moving_side)), *self.cfg.refine_sides)

    def _adapt_moving_side(self, seconds: float) -> None:
        """Scale the moving size so that its frames take about the budget (rays ~ side^2)."""
        side = self._moving_side * math.sqrt(self.cfg.moving_budget_s / max(seconds, 1e-6))
        self._moving_side = float(np.clip(side, MIN_MOVING_SIDE, self.cfg.moving_side))

    def _render_loop(self) -> None:
        torch.set_grad_enabled(False)
        while not self._stop.is_set():
            did = False
            for cid, state in list(self._clients.items()):
                client = self.server.get_clients().get(cid)
                if client is None or self._model is None:
                    continue
                did |= self._serve(client, state)
            if not did:
                self._wake.wait(0.05)
                self._wake.clear()

    def _serve(self, client, state: _ClientState) -> bool:
        """Render the next frame ``client`` needs (moving size after a change, then the
        refinements); whether one was rendered."""
        key = self._camera_key(client)
        if key is None:
            return False
        now = time.perf_counter()
        if key != state.key:
            state.key, state.level, state.changed = key, -1, now
        sides = self._sides()
        if state.level == -1:
            level = 0
        elif state.level + 1 < len(sides) and now - state.changed >= self.cfg.settle_s:
            level = state.level + 1
        else:
            return False
        model = self._model
        cam = client.camera
        pose = pose_from_viser(cam.wxyz, cam.position)
        pinhole = viewer_camera(float(cam.fov), float(cam.aspect), sides[level])
        abandon = (
            (lambda: False)
            if level == 0
            else (lambda: self._stop.is_set() or self._camera_key(client) != key)
        )
        try:
            frame = render_view_blocks(model, pose, pinhole, self.chunk, self.autocast, abandon)
        except (
            Exception
        ):  # a bad frame must not end the viewer; it is logged and the next one tried
            log.exception("viewer: rendering a frame failed")
            state.level = len(sides)
            return True
        if frame is None:
            self.stats.abandoned += 1
            return True
        rgb = np.round(np.clip(srgb_from_linear(frame.rgb), 0, 1) * 255).astype(np.uint8)
        depth = np.where(frame.z_depth > 0, frame.z_depth, NO_SURFACE_DEPTH).astype(np.float32)
        client.scene.set_background_image(
            rgb, format="jpeg", jpeg_quality=self.cfg.jpeg_quality, depth=depth
        )
        state.level = level
        s = self.stats
        s.frames, s.last_side, s.last_seconds = s.frames + 1, sides[level], frame.seconds
        if level == 0:
            s.moving_seconds.append(frame.seconds)
            self._adapt_moving_side(frame.seconds)
        self.status.content = self._status_text()
        return True

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30)
        self.server.stop()


# --------------------------------------------------------------------------------------------
# Runs and training


def open_run_viewer(
    run_dir: str | Path, data_dir: str | Path | None = None, cfg: ViewerConfig = ViewerConfig()
) -> FieldViewer:
    """A viewer of the trained run ``run_dir`` (its latest checkpoint) with its training cameras."""
    run_cfg, model, ckpt, meta, autocast, _, _ = open_run(run_dir)
    scene = scene_from_dataset(data_dir or meta["data_dir"], run_cfg.data, model.box)
    v = FieldViewer(
        scene,
        model,
        run_cfg.train.chunk_rays,
        autocast,
        cfg,
        title=f"nerflab: {Path(run_dir).name}",
    )
    v.step = ckpt["step"]
    return v


class TrainingFeed:
    """The trainer's per-step callback that hands the viewer a copy of the model at most every
    ``every_s`` seconds (module docstring)."""

    def __init__(self, viewer: FieldViewer, every_s: float = 2.0):
        self.viewer, self.every_s = viewer, every_s
        self._last = -math.inf
        self.copies = 0

    def __call__(self, step: int, model: torch.nn.Module, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < self.every_s:
            return
        with torch.no_grad():
            snapshot = copy.deepcopy(model).eval().requires_grad_(False)
        self.viewer.set_model(snapshot, step)
        self._last = time.perf_counter()
        self.copies += 1


# --------------------------------------------------------------------------------------------
# The CLIs: nerflab view RUN, nerflab train --view
