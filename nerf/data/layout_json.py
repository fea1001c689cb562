"""Datasets described by ``transforms.json`` files: nerflab, nerfstudio and instant-ngp style (one
``transforms.json``, splits by ``*_filenames`` lists, a per-frame ``split``, or every 8th frame
held out) and the Blender NeRF-synthetic layout (``transforms_{train,val,test}.json``).

Each reader returns ``(layout, top-level meta, {split: frames})`` or None when the files of its
layout are not there (:data:`nerf.data.loader.LAYOUT_READERS` tries them in order).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.core.conventions import holdout_split
from pipeline.core.errors import DatasetError
from pipeline.core.fsutil import read_json_object


def read_transforms_json(root: Path) -> tuple[str, dict, dict[str, list[dict]]] | None:
    """The nerflab / nerfstudio layout of ``root/transforms.json`` (None: no such file)."""
    tj = root / "transforms.json"
    if not tj.is_file():
        return None
    meta = read_json_object(tj, DatasetError)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{tj}: no frames")
    by_path = {f.get("file_path"): f for f in frames}
    lists = {s: meta.get(f"{s}_filenames") for s in ("train", "val", "test")}
    if lists["train"] is not None:
        layout = "nerflab" if "aabb" in meta else "nerfstudio"
        out = {}
        for s, names in lists.items():
            missing = [n for n in (names or []) if n not in by_path]
            if missing:
                raise DatasetError(
                    f"{tj}: {s}_filenames lists frames that are not in frames: {missing[:3]}"
                )
            out[s] = [by_path[n] for n in (names or [])]
        return layout, meta, out
    if all("split" in f for f in frames):
        return (
            "nerfstudio",
            meta,
            {s: [f for f in frames if f["split"] == s] for s in ("train", "val", "test")},
        )
    split_of = [holdout_split(i, len(frames)) for i in range(len(frames))]
    return (
        "nerfstudio",
        meta,
        {s: [f for f, si in zip(frames, split_of) if si == s] for s in ("train", "val", "test")},
    )


def read_blender(root: Path) -> tuple[str, dict, dict[str, list[dict]]] | None:
    """The Blender NeRF-synthetic layout (``transforms_{split}.json``; None: no train file)."""
    if not (root / "transforms_train.json").is_file():
        return None
    out, meta = {}, {}
    for s in ("train", "val", "test"):
        p = root / f"transforms_{s}.json"
        if p.is_file():
            m = read_json_object(p, DatasetError)
            meta = meta or {k: v for k, v in m.items() if k != "frames"}
            out[s] = m.get("frames", [])
        else:
            out[s] = []
    return "blender", meta, out
