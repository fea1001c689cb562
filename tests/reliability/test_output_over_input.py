"""An output that is an input, contains one or lies inside one is refused before any work."""

from __future__ import annotations

import pytest

from pipeline.commands.main import main


def _inputs(tmp_path):
    for d in ("data", "run", "v"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "keep.txt").write_text("precious")
    (tmp_path / "v" / "x.mp4").write_bytes(b"not really a video")
    return tmp_path


CASES = [
    (["train", "{t}/data", "--out", "{t}/data"], "is the input DATA_DIR"),
    (["render", "{t}/run", "--out", "{t}/run"], "is the input RUN_DIR"),
    (["eval", "{t}/run", "--out", "{t}/run"], "is the input RUN_DIR"),
    (["render", "{t}/run", "--out", "{t}/data", "--data", "{t}/data"], "is the input --data"),
    (["pose", "{t}/data", "--out", "{t}/data"], "is the input DATA_DIR"),
    (["pose", "{t}/data", "--out", "{t}/data/pose"], "lies inside the input DATA_DIR"),
    (["train", "{t}/data", "--out", "{t}"], "contains the input DATA_DIR"),
    (["frames", "{t}/v/x.mp4", "--out", "{t}/v"], "contains the input the video"),
    (["train", "{t}/link", "--out", "{t}/data"], "is the input DATA_DIR"),  # a symlink to it
    (["run", "--images", "{t}/data", "--out", "{t}/data"], "is the input --images"),
]


@pytest.mark.parametrize(
    "argv, message", CASES, ids=[" ".join(c[0][:1] + c[0][2:3]) for c in CASES]
)
def test_an_output_over_an_input_is_refused_and_the_input_kept(tmp_path, capsys, argv, message):
    t = _inputs(tmp_path)
    (t / "link").symlink_to(t / "data")
    code = main([a.format(t=t) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert "choose an output outside every input" in err
    for d in ("data", "run", "v"):
        assert (t / d / "keep.txt").read_text() == "precious"
