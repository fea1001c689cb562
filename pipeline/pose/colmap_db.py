"""COLMAP's ``database.db`` edited as the SQLite file it is, for the one edit pycolmap has no call
for: putting the image ids into a chosen order.

COLMAP numbers images in the order its feature extractor finishes them: with one thread, the order
of the names it was given; with several, whichever image is done first. The features of an image
are the same either way; only the ids differ, and the ids decide the order of everything after
(pairs, mapping), so a run with several extraction threads maps differently from run to run until
the ids are put back into the names' order (:func:`renumber_images`).

Tables of the schema that hold an image id (COLMAP 3.12+ adds rigs and frames; older ones lack
them): ``images``, ``keypoints``, ``descriptors``, ``frame_data.data_id`` (of camera sensors),
``pose_priors.corr_data_id``; ``frames`` are renumbered with their image (one image a frame, as
the extractor makes them). Matches are keyed by pairs of image ids: renumbering is for a database
that has none yet.
"""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

from pipeline.core.errors import NerflabError

_OFFSET = 1 << 30  # ids are first moved above every id in use, then down to their new values
_CAMERA_SENSOR = 0  # COLMAP's SensorType.CAMERA


def _tables(c: sqlite3.Connection) -> set[str]:
    return {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _image_id_columns(c: sqlite3.Connection, tables: set[str]) -> list[tuple[str, str, str]]:
    """``(table, column, condition)`` of every column of ``tables`` that holds an image id."""
    cols = {t: {r[1] for r in c.execute(f"PRAGMA table_info({t})")} for t in tables}
    camera = f"sensor_type = {_CAMERA_SENSOR}"
    out = [
        (t, "image_id", "")
        for t in ("images", "keypoints", "descriptors", "pose_priors")
        if "image_id" in cols.get(t, ())
    ]
    if "corr_data_id" in cols.get("pose_priors", ()):
        out.append(("pose_priors", "corr_data_id", f"corr_{camera}"))
    if "data_id" in cols.get("frame_data", ()):
        out.append(("frame_data", "data_id", camera))
    return out


def image_order(db_path: Path) -> list[str]:
    """The database's image names in the order of their ids."""
    with closing(sqlite3.connect(db_path)) as c:
        return [r[0] for r in c.execute("SELECT name FROM images ORDER BY image_id")]


def renumber_images(db_path: Path, names: list[str]) -> bool:
    """Give the database's images the ids 1, 2, ... in the order of ``names`` (every image of the
    database, each once); returns whether any id changed. Refuses (NerflabError, the database
    untouched) a database that already holds matches, or whose images are not ``names``."""
    with closing(sqlite3.connect(db_path)) as c:
        ids = dict(c.execute("SELECT name, image_id FROM images"))
        if sorted(ids) != sorted(names) or len(set(names)) != len(names):
            raise NerflabError(f"{db_path}: its images are not the {len(names)} names to order")
        new = {ids[n]: k + 1 for k, n in enumerate(names)}
        if all(old == k for old, k in new.items()):
            return False
        tables = _tables(c)
        if any(
            c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
            for t in ("matches", "two_view_geometries")
            if t in tables
        ):
            raise NerflabError(f"{db_path}: holds matches; its images cannot be renumbered")
        columns = _image_id_columns(c, tables)
        frame_of = (
            dict(
                c.execute(
                    "SELECT data_id, frame_id FROM frame_data WHERE sensor_type = ?",
                    (_CAMERA_SENSOR,),
                )
            )
            if "frames" in tables and "frame_data" in tables
            else {}
        )
        with c:  # one transaction: all of it or none
            for old, k in new.items():
                _move(c, columns, old, k + _OFFSET, frame_of.get(old))
            moved = columns + (
                [("frames", "frame_id", ""), ("frame_data", "frame_id", "")] if frame_of else []
            )
            for table, col, cond in moved:
                where = f"{col} >= ?" + (f" AND {cond}" if cond else "")
                c.execute(f"UPDATE {table} SET {col} = {col} - ? WHERE {where}", (_OFFSET, _OFFSET))
        return True


def _move(
    c: sqlite3.Connection,
    columns: list[tuple[str, str, str]],
    old: int,
    new: int,
    frame: int | None,
) -> None:
    for table, col, cond in columns:
        where = f"{col} = ?" + (f" AND {cond}" if cond else "")
        c.execute(f"UPDATE {table} SET {col} = ? WHERE {where}", (new, old))
    if frame is not None:  # the image's frame takes the image's new id
        c.execute("UPDATE frames SET frame_id = ? WHERE frame_id = ?", (new, frame))
        c.execute("UPDATE frame_data SET frame_id = ? WHERE frame_id = ?", (new, frame))
