"""Device and precision decisions, and the reasons recorded in meta.json."""

from __future__ import annotations

import re

import pytest
import torch

from nerf.engine import precision


@pytest.mark.parametrize("has_bf16,expected", [(True, "bf16"), (False, "fp32")])
def test_auto_precision_on_the_cpu_follows_its_bf16_units(monkeypatch, has_bf16, expected):
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: has_bf16)
    choice, why = precision.resolve_precision("auto", torch.device("cpu"))
    assert choice == expected and why.startswith("auto: ")
    # The reason says what the choice does; no timing figure (those depend on the machine).
    assert "measured" not in why and not re.search(r"\d(\.\d+)?\s*x\b", why)


@pytest.mark.parametrize("requested", ["fp32", "bf16"])
def test_requested_precision_is_kept(requested):
    assert precision.resolve_precision(requested, torch.device("cpu")) == (
        requested,
        f"{requested} requested",
    )


def test_autocast_factory():
    assert precision.autocast_factory("fp32", torch.device("cpu")) is None
    ac = precision.autocast_factory("bf16", torch.device("cpu"))
    with ac():
        y = torch.nn.functional.linear(torch.ones(2, 4), torch.ones(3, 4))
    assert y.dtype == torch.bfloat16


def test_pick_device():
    assert precision.pick_device().type == ("cuda" if torch.cuda.is_available() else "cpu")
