"""Real photographs for the slow tests: downscaled copies of public photo sets, never committed.

    python -m tests.real_photos SOURCE OUT [--max-side 1024]

``SOURCE`` is a folder of JPEGs or a git repository (a checkout or a bare mirror) and a folder in
it, as ``REPO:FOLDER`` (e.g. a mirror of ``alicevision/dataset_monstree`` and ``full``, or of
``cvg/Hierarchical-Localization`` and ``datasets/sacre_coeur/mapping``). Each JPEG is written to
``OUT`` at most ``--max-side`` pixels on its longer side, in its stored orientation with its EXIF
block kept (orientation, camera, 35 mm-equivalent focal length stay true of the copy). Blobs a
mirror stores as pointers or does not hold are skipped, and said. Calibrated cameras in Strecha's
``.camera`` text format (``K``, distortion, ``R``, centre, size; e.g. the ``gt_dense_cameras`` of
``openMVG/SfM_quality_evaluation``'s ``fountain-P11``) are copied as they are.

The slow tests in ``tests/pipeline/pose/test_real_photos.py`` read ``$NERFLAB_REAL_PHOTOS/<set>``
(``monstree``, ``sacre_coeur``, ``fountain/images`` with ``fountain/cameras``, and ``fox``: a
mirror of ``NVlabs/instant-ngp`` and ``data/nerf/fox/images`` with ``--max-side 1920``, its 50
phone photos at full size) and skip when it is not there.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

from PIL import Image

JPEG_SUFFIXES = (".jpg", ".jpeg")
CAMERA_SUFFIX = ".camera"  # a calibrated camera in Strecha's text format, copied verbatim


def downscaled_copy(data: bytes, out: Path, max_side: int) -> None:
    """``data`` (a JPEG) written to ``out`` at most ``max_side`` pixels a side, EXIF kept."""
    im = Image.open(io.BytesIO(data))
    exif = im.info.get("exif", b"")
    s = min(1.0, max_side / max(im.size))
    size = (max(1, round(im.width * s)), max(1, round(im.height * s)))
    im.draft("RGB", size)
    im = im.convert("RGB").resize(size, Image.LANCZOS)
    im.save(out, "JPEG", quality=92, exif=exif)


def _git_blobs(repo: str, folder: str) -> list[tuple[str, bytes | None]]:
    names = subprocess.run(
        ["git", f"--git-dir={repo}", "ls-tree", "--name-only", "HEAD", f"{folder.rstrip('/')}/"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    out = []
    for name in names:
        if not name.lower().endswith((*JPEG_SUFFIXES, CAMERA_SUFFIX)):
            continue
        r = subprocess.run(
            ["git", f"--git-dir={repo}", "cat-file", "blob", f"HEAD:{name}"], capture_output=True
        )
        out.append((Path(name).name, r.stdout if r.returncode == 0 else None))
    return out


def _sources(source: str) -> list[tuple[str, bytes | None]]:
    if ":" in source and not Path(source).is_dir():
        repo, folder = source.split(":", 1)
        git_dir = Path(repo) / ".git" if (Path(repo) / ".git").is_dir() else Path(repo)
        return _git_blobs(str(git_dir), folder)
    return [
        (p.name, p.read_bytes())
        for p in sorted(Path(source).iterdir())
        if p.suffix.lower() in (*JPEG_SUFFIXES, CAMERA_SUFFIX)
    ]


USAGE = "usage: python -m tests.real_photos SOURCE OUT [--max-side N]"


def source_out_max_side(
    argv: list[str] | None, default_max_side: int, usage: str
) -> tuple[str, Path, int] | None:
    """``SOURCE OUT [--max-side N]`` of a script's command line (``sys.argv`` when None); None,
    with ``usage`` printed, when it is not that."""
    args = list(sys.argv[1:] if argv is None else argv)
    max_side = default_max_side
    if "--max-side" in args:
        i = args.index("--max-side")
        max_side = int(args[i + 1])
        del args[i : i + 2]
    if len(args) != 2:
        print(usage, file=sys.stderr)
        return None
    return args[0], Path(args[1]), max_side


def main(argv: list[str] | None = None) -> int:
    parsed = source_out_max_side(argv, 1024, USAGE)
    if parsed is None:
        return 2
    source, out, max_side = parsed
    out.mkdir(parents=True, exist_ok=True)
    written, skipped = 0, []
    for name, data in _sources(source):
        try:
            if name.endswith(CAMERA_SUFFIX) and data:
                (out / name).write_bytes(data)
                written += 1
                continue
            if data is None or len(data) < 1000:
                raise OSError("not stored (a pointer or a missing blob)")
            downscaled_copy(data, out / name, max_side)
            written += 1
        except OSError as e:
            skipped.append(f"{name} ({e})")
    print(f"{out}: {written} files (photos at most {max_side} px a side); skipped {len(skipped)}")
    for s in skipped:
        print(f"  skipped {s}", file=sys.stderr)
    return 0 if written else 1


if __name__ == "__main__":
    sys.exit(main())
