"""Helpers shared by the tests (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from nerf import config as C
from pipeline.core.colmap_io import MODEL_IDS, ColmapModel
from pipeline.core.conventions import Pinhole, _check_pose, pixel_directions_opengl
from synth.layouts import write_blender_layout


def load_transforms(ds: Path) -> dict:
    return json.loads((ds / "transforms.json").read_text())


def pose_and_cam(ds: Path, frame: int):
    t = load_transforms(ds)
    f = t["frames"][frame]
    cam = Pinhole(t["fl_x"], t["fl_y"], t["cx"], t["cy"], t["w"], t["h"])
    return np.array(f["transform_matrix"]), cam, f


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def synth_argv(
    scene: str, out: Path, *extra: str, res: int, views: int, spp: int | None = None
) -> list[str]:
    """The words of a quiet ``nerflab synth`` of a small dataset (``python -m`` takes them too),
    ``extra`` after them."""
    argv = ["synth", "--scene", scene, "--out", str(out), "--res", str(res), "--views", str(views)]
    if spp is not None:
        argv += ["--spp", str(spp)]
    return [*argv, "-q", *extra]


def tiny_mlp(
    *, depth: int, width: int, color_width: int, pos_freqs: int, samples: int
) -> C.RunConfig:
    """``paper-small`` shrunk to seconds on a CPU: a ``depth`` x ``width`` MLP with a skip at layer
    1 and 2 view-direction frequencies, ``samples`` coarse and as many fine samples a ray, fp32, no
    validation (the rest of the train section is the preset's)."""
    return C.replace(
        C.get_preset("paper-small"),
        preset="tiny",
        field={
            "depth": depth,
            "width": width,
            "skips": (1,),
            "color_width": color_width,
            "pos_freqs": pos_freqs,
            "dir_freqs": 2,
        },
        sampling={"n_coarse": samples, "n_fine": samples},
        train={"val_every": 0, "precision": "fp32"},
    )


# ``fast`` with a 4-level, 2^12 hash grid and a 64-step march on a 16^3 occupancy grid that starts
# updating at step 2: 8 steps of 128 rays, a checkpoint every 4.
SMALL_FAST = C.replace(
    C.get_preset("fast"),
    field={"levels": 4, "log2_table_size": 12, "hidden_width": 16},
    sampling={
        "march_steps": 64,
        "occupancy_resolution": 16,
        "occupancy_update_every": 2,
        "occupancy_warmup": 2,
    },
    train={"iters": 8, "batch_rays": 128, "val_every": 0, "ckpt_every": 4, "log_every": 1},
)
# ``fast`` as ``tiny-fast``: a 4-level hash grid up to 64 cells, 20 steps of 256 rays (the run
# ``tiny_run`` of tests/pipeline/conftest.py).
TINY_FAST = C.replace(
    C.get_preset("fast"),
    preset="tiny-fast",
    field={"levels": 4, "log2_table_size": 12, "finest_resolution": 64, "hidden_width": 16},
    sampling={"march_steps": 64, "occupancy_resolution": 16},
    train={"iters": 20, "batch_rays": 256, "val_every": 0, "ckpt_every": 10},
)


class Killed(Exception):
    """What :func:`kill_at`'s callback raises."""


def kill_at(step: int):
    """A ``progress`` callback for :func:`nerf.trainer.train` that stops the run dead at ``step``
    (raises :class:`Killed`), as a kill would: what it wrote by then stays."""

    def kill(at, total, res, elapsed):
        if at == step:
            raise Killed

    return kill


def to_blender_layout(src: Path, dst: Path) -> Path:
    """The NeRF-synthetic layout of the nerflab dataset ``src`` (no aabb, no meta.json),
    in ``dst``."""
    write_blender_layout(Path(src), Path(dst))
    return Path(dst)


# The flat ``field`` tables that config.json held before the field config was split by kind.
LEGACY_FAST_FIELD = {
    "kind": "hashgrid",
    "depth": 8,
    "width": 256,
    "skips": [4],
    "pos_freqs": 10,
    "dir_freqs": 4,
    "positional_encoding": True,
    "include_input": True,
    "view_dependence": True,
    "color_width": 128,
    "density_activation": "softplus",
    "levels": 12,
    "features_per_level": 2,
    "log2_table_size": 17,
    "base_resolution": 16,
    "finest_resolution": 512,
    "hidden_width": 32,
    "sh_degree": 3,
}
LEGACY_PAPER_SMALL_FIELD = {
    "kind": "mlp",
    "depth": 4,
    "width": 128,
    "skips": [2],
    "pos_freqs": 10,
    "dir_freqs": 4,
    "positional_encoding": True,
    "include_input": True,
    "view_dependence": True,
    "color_width": 64,
    "density_activation": "softplus",
    "levels": 16,
    "features_per_level": 2,
    "log2_table_size": 19,
    "base_resolution": 16,
    "finest_resolution": 1024,
    "hidden_width": 64,
    "sh_degree": 4,
}


def write_colmap_model(
    model: ColmapModel,
    model_dir: str | Path,
    ext: str = "bin",
    tracks: list[list[int]] | None = None,
    errors: list[float] | None = None,
) -> None:
    """Write ``model`` in COLMAP's ``bin`` or ``txt`` format: the cameras, the poses and the points,
    with each point's ``tracks`` (the image ids that saw it; none without) and mean reprojection
    ``errors`` (0 without). No 2-D observations: no reader here uses them."""
    tracks = tracks if tracks is not None else [[] for _ in model.points]
    errors = errors if errors is not None else [0.0] * len(model.points)
    d = Path(model_dir)
    d.mkdir(parents=True, exist_ok=True)
    cams, imgs = sorted(model.cameras.values()), sorted(model.images.values(), key=lambda im: im.id)
    if ext == "txt":
        (d / "cameras.txt").write_text(
            "".join(
                f"{c.id} {c.model} {c.width} {c.height} "
                f"{' '.join(repr(float(p)) for p in c.params)}\n"
                for c in cams
            )
        )
        (d / "images.txt").write_text(
            "".join(
                f"{im.id} {' '.join(repr(float(v)) for v in (*im.qvec, *im.tvec))} {im.camera_id} "
                f"{im.name}\n\n"
                for im in imgs
            )
        )
        (d / "points3D.txt").write_text(
            "".join(
                f"{k + 1} {' '.join(repr(float(v)) for v in p)} {' '.join(str(int(v)) for v in c)} "
                f"{errors[k]!r}{''.join(f' {i} 0' for i in tracks[k])}\n"
                for k, (p, c) in enumerate(zip(model.points, model.colours))
            )
        )
        return
    if ext != "bin":
        raise ValueError(f"ext must be 'bin' or 'txt', got {ext!r}")
    b = [struct.pack("<Q", len(cams))]
    for c in cams:
        b.append(struct.pack("<iiQQ", c.id, MODEL_IDS[c.model][0], c.width, c.height))
        b.append(struct.pack("<" + "d" * len(c.params), *c.params))
    (d / "cameras.bin").write_bytes(b"".join(b))
    b = [struct.pack("<Q", len(imgs))]
    for im in imgs:
        b.append(
            struct.pack("<i7di", im.id, *im.qvec, *im.tvec, im.camera_id)
            + im.name.encode()
            + b"\x00"
        )
        b.append(struct.pack("<Q", 0))
    (d / "images.bin").write_bytes(b"".join(b))
    b = [struct.pack("<Q", len(model.points))]
    for k, (p, c) in enumerate(zip(model.points, model.colours)):
        tr = tracks[k]
        b.append(struct.pack("<Q3d3BdQ", k + 1, *p, *(int(v) for v in c), errors[k], len(tr)))
        b.append(struct.pack("<" + "ii" * len(tr), *(x for i in tr for x in (i, 0))))
    (d / "points3D.bin").write_bytes(b"".join(b))


def unproject_z_depth_opengl(
    z_depth: np.ndarray, world_from_cam: np.ndarray, cam: Pinhole
) -> np.ndarray:
    """World points ``[h, w, 3]`` at pixel centres from a z-depth map ``[h, w]`` (OpenGL camera):
    the inverse of :func:`pipeline.core.conventions.project_opengl`, the tests' oracle."""
    m = _check_pose(world_from_cam)
    p_cam = pixel_directions_opengl(cam) * np.asarray(z_depth)[..., None]
    return p_cam @ m[:3, :3].T + m[:3, 3]


def to_mipnerf_multiscale(src: Path, dst: Path, levels: int = 4) -> Path:
    """mip-NeRF's multi-scale Blender layout of the nerflab dataset ``src``, made as mip-NeRF's
    conversion script makes it: every image box-downsampled by 2, 4, 8 (``r_0_d1.png`` ...), each
    frame with its own ``w``/``h`` and ``lossmult = 4^k`` (no ``scale`` key, no aabb), in
    ``dst``."""
    import json

    import numpy as np
    from PIL import Image

    blender = to_blender_layout(src, Path(dst).parent / (Path(dst).name + "-blender"))
    dst = Path(dst)
    for split in ("train", "val", "test"):
        meta = json.loads((blender / f"transforms_{split}.json").read_text())
        frames = []
        (dst / split).mkdir(parents=True, exist_ok=True)
        for f in meta["frames"]:
            img = np.asarray(Image.open(blender / (f["file_path"] + ".png")), np.float64)
            name = Path(f["file_path"]).name
            for k in range(levels):
                h, w = img.shape[0] >> k, img.shape[1] >> k
                small = img[: h << k, : w << k].reshape(h, 1 << k, w, 1 << k, -1).mean((1, 3))
                stem = name if k == 0 else f"{name}_d{k}"
                Image.fromarray(np.round(small).astype(np.uint8)).save(dst / split / f"{stem}.png")
                frames.append(
                    {
                        "file_path": f"./{split}/{stem}",
                        "transform_matrix": f["transform_matrix"],
                        "w": w,
                        "h": h,
                        "lossmult": float(4**k),
                    }
                )
        meta["frames"] = frames
        (dst / f"transforms_{split}.json").write_text(json.dumps(meta))
    return dst
