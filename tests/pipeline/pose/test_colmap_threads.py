"""The features and matches of the pose stage are the same on any number of threads, and the image
ids of COLMAP's database can be put into the names' order."""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core.errors import NerflabError
from pipeline.pose.colmap import SfmOptions, features_and_matches
from pipeline.pose.colmap_db import image_order, renumber_images

TABLES = ("images", "keypoints", "descriptors", "matches", "two_view_geometries", "frame_data")


def _dump(db: Path) -> dict[str, list]:
    with closing(sqlite3.connect(db)) as c:
        have = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        return {t: list(c.execute(f"SELECT * FROM {t} ORDER BY 1, 2")) for t in TABLES if t in have}


def _crops(folder: Path, n: int = 12, side: int = 160) -> list[str]:
    """``n`` overlapping crops of one smooth random texture: pairs SIFT can match and verify."""
    rng = np.random.default_rng(0)
    big = rng.random((48, 48, 3))
    texture = np.asarray(
        Image.fromarray((big * 255).astype(np.uint8)).resize((480, 480), Image.BICUBIC)
    )
    folder.mkdir()
    names = []
    for i in range(n):
        x, y = 20 + 22 * i, 25 + 17 * (i % 3)
        name = f"c{i:02d}.png"
        Image.fromarray(texture[y : y + side, x : x + side]).save(folder / name)
        names.append(name)
    return names


def test_features_and_matches_are_the_same_on_one_thread_and_on_two(tmp_path):
    names = _crops(tmp_path / "img")
    dumps = []
    for threads in (1, 2):
        db = tmp_path / f"t{threads}.db"
        features_and_matches(db, tmp_path / "img", names, SfmOptions(extraction_threads=threads))
        assert image_order(db) == names
        dumps.append(_dump(db))
    one, two = dumps
    assert len(one["two_view_geometries"]) > 0  # verified pairs to compare
    for table in one:
        assert one[table] == two[table], table


def _db(path: Path, ids: dict[str, int], frames: bool = True) -> None:
    """A database of COLMAP's schema (the tables that hold image ids) with the given ids."""
    with closing(sqlite3.connect(path)) as c, c:
        c.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT, camera_id INT)")
        c.execute("CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY, rows INT, data BLOB)")
        c.execute("CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY, rows INT, data BLOB)")
        c.execute("CREATE TABLE matches (pair_id INTEGER PRIMARY KEY, rows INT, data BLOB)")
        if frames:
            c.execute("CREATE TABLE frames (frame_id INTEGER PRIMARY KEY, rig_id INT)")
            c.execute(
                "CREATE TABLE frame_data "
                "(frame_id INT, data_id INT, sensor_id INT, sensor_type INT)"
            )
        for name, i in ids.items():
            c.execute("INSERT INTO images VALUES (?, ?, 1)", (i, name))
            c.execute("INSERT INTO keypoints VALUES (?, ?, ?)", (i, len(name), name.encode()))
            c.execute("INSERT INTO descriptors VALUES (?, ?, ?)", (i, 1, name.encode() * 2))
            if frames:
                c.execute("INSERT INTO frames VALUES (?, 1)", (i + 100,))
                c.execute("INSERT INTO frame_data VALUES (?, ?, 1, 0)", (i + 100, i))


@pytest.mark.parametrize("frames", [True, False])  # COLMAP 3.12+ has frames, older ones not
def test_renumbering_gives_the_names_order_and_keeps_each_images_rows(tmp_path, frames):
    db = tmp_path / "database.db"
    _db(db, {"b.png": 1, "c.png": 2, "a.png": 3, "d.png": 4}, frames)
    names = ["a.png", "b.png", "c.png", "d.png"]
    assert renumber_images(db, names)
    assert image_order(db) == names
    with closing(sqlite3.connect(db)) as c:
        new = dict(c.execute("SELECT name, image_id FROM images"))
        assert new == {n: k + 1 for k, n in enumerate(names)}
        for name, i in new.items():
            assert c.execute("SELECT data FROM keypoints WHERE image_id = ?", (i,)).fetchone() == (
                name.encode(),
            )
            assert c.execute(
                "SELECT data FROM descriptors WHERE image_id = ?", (i,)
            ).fetchone() == (name.encode() * 2,)
        if frames:  # each image's frame takes its id, and still holds it
            assert sorted(c.execute("SELECT frame_id, data_id FROM frame_data")) == [
                (k, k) for k in range(1, 5)
            ]
            assert sorted(r[0] for r in c.execute("SELECT frame_id FROM frames")) == [1, 2, 3, 4]
    assert not renumber_images(db, names)  # already in order: nothing to do


def test_renumbering_refuses_other_names_or_a_matched_database_and_leaves_it(tmp_path):
    db = tmp_path / "database.db"
    _db(db, {"b.png": 1, "a.png": 2})
    before = _dump(db)
    with pytest.raises(NerflabError, match=r"database.db: its images are not the 2 names"):
        renumber_images(db, ["a.png", "x.png"])
    with closing(sqlite3.connect(db)) as c, c:
        c.execute("INSERT INTO matches VALUES (1, 3, x'00')")
    with pytest.raises(NerflabError, match="holds matches"):
        renumber_images(db, ["a.png", "b.png"])
    after = _dump(db)
    assert after["images"] == before["images"] and after["keypoints"] == before["keypoints"]
