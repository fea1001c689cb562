"""The pipeline's steps: typed, each with the directory it writes, and the report they point to."""

from pathlib import Path

import pytest

from pipeline.orchestrate import runner as R


@pytest.mark.parametrize("poses", ["colmap", "true"])
def test_run_prints_the_report_of_the_eval_it_ran(tmp_path, monkeypatch, capsys, poses):
    monkeypatch.setattr(R.subprocess, "call", lambda argv: 0)  # every step succeeds
    assert R.run_pipeline("default", "fast", poses, tmp_path, 32, 4, 1) == 0
    report = tmp_path / f"eval-fast-{poses}" / "index.html"
    assert f"report: {report}" in capsys.readouterr().out


def test_each_step_knows_the_directory_it_writes(tmp_path):
    steps = R.plan("default", "fast", "colmap", tmp_path, 32, 4, 1)
    assert [s.name for s in steps] == ["synth", "pose", "train", "eval"]
    for s in steps:
        assert s.args[0] == s.name and s.args[s.args.index("--out") + 1] == str(s.out)
        assert s.marker.is_relative_to(s.out)
    # a run is done when its meta.json says complete and its final.pt exists
    assert steps[2].marker == Path(steps[2].out) / "meta.json"
    assert steps[2].hands_on == (Path(steps[2].out) / "checkpoints" / "final.pt",)
