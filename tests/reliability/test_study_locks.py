"""Study directories (ablation, trade-off) have one writer: a second is refused at once,
naming the holder."""

from __future__ import annotations

import os

import pytest

from pipeline.core.fsutil import LockedError, directory_lock
from pipeline.studies import ablation_study as ablation
from pipeline.studies import tradeoff_study as tradeoff


def test_a_second_ablation_on_one_directory_is_refused(tmp_path):
    out = tmp_path / "study"
    with directory_lock(out, "ablation study"):
        with pytest.raises(LockedError, match=rf"pid {os.getpid()}"):
            ablation.run_study(out, "quick", scenes=["default"], models=("fast",))
    assert not (out / "data").exists()  # refused before any dataset was made


def test_a_second_tradeoff_on_one_directory_is_refused(tmp_path):
    out = tmp_path / "study"
    with directory_lock(out, "trade-off study"):
        with pytest.raises(LockedError, match=rf"pid {os.getpid()}"):
            tradeoff.run_study(tradeoff.Study(out, ["default"], 32, {}, 1))
    assert not (out / "data").exists()


def test_a_study_directory_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "study"
    f.write_text("keep")
    with pytest.raises(Exception, match="exists and is not a directory"):
        ablation.run_study(f, "quick", scenes=["default"], models=("fast",))
    assert f.read_text() == "keep"
