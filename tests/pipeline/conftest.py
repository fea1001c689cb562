"""Fixtures of the pipeline tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from nerf.trainer import train
from tests.helpers import TINY_FAST


@pytest.fixture(scope="module")
def tiny_run(tiny_sphere, tmp_path_factory) -> Path:
    """A :data:`~tests.helpers.TINY_FAST` run on the session's sphere dataset (trained again for
    each module that uses it)."""
    run = tmp_path_factory.mktemp("runs") / "run"
    train(TINY_FAST, tiny_sphere, run)
    return run
