"""Run configs: one config type per field kind, strict parsing, old flat config.json files,
the flags."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path

import pytest

import nerf
from nerf import config as C
from pipeline.commands import train as cli
from pipeline.core.errors import ConfigError
from tests.helpers import LEGACY_FAST_FIELD, LEGACY_PAPER_SMALL_FIELD


# config.json's field table of the "fast" preset as the flat FieldConfig wrote it (every key of both
# kinds), verbatim from a run directory written before the split.
def test_each_field_kind_has_only_its_own_settings():
    assert isinstance(C.get_preset("paper").field, C.MlpFieldConfig)
    assert isinstance(C.get_preset("paper-small").field, C.MlpFieldConfig)
    assert isinstance(C.get_preset("fast").field, C.HashGridFieldConfig)
    assert isinstance(C.get_preset("balanced").field, C.HashGridFieldConfig)
    mlp, grid = (
        {f.name for f in dataclasses.fields(c)} for c in (C.MlpFieldConfig, C.HashGridFieldConfig)
    )
    assert "levels" not in mlp and "pos_freqs" not in grid
    assert mlp & grid == {
        "kind",
        "positional_encoding",
        "view_dependence",
    }  # the shared ablation switches


def test_round_trip_writes_only_the_kinds_keys():
    for name, cfg in C.PRESETS.items():
        d = json.loads(json.dumps(C.to_dict(cfg)))  # through JSON, as config.json
        assert C.from_dict(d) == cfg, name
        assert set(d["field"]) == {f.name for f in dataclasses.fields(type(cfg.field))}


@pytest.mark.parametrize(
    "legacy,preset", [(LEGACY_FAST_FIELD, "fast"), (LEGACY_PAPER_SMALL_FIELD, "paper-small")]
)
def test_old_flat_field_tables_still_load(legacy, preset):
    d = C.to_dict(C.get_preset(preset))
    d["field"] = dict(legacy)
    expected = C.get_preset(preset)
    if (
        preset == "fast"
    ):  # runs written before the direction warm-up, the opponent colour basis and footprints
        # trained without them, and load so
        expected = C.replace(
            expected, field={"dir_warmup_steps": 0, "color_basis": "rgb", "footprint": "off"}
        )
    assert C.from_dict(json.loads(json.dumps(d))) == expected


def test_old_flat_field_table_drops_the_other_kinds_keys_whatever_their_values():
    # An old hash-grid run started with --pos-freqs 5 (which the hash grid never read).
    d = C.to_dict(C.get_preset("fast"))
    d["field"] = dict(LEGACY_FAST_FIELD, pos_freqs=5, width=64)
    assert (
        C.from_dict(d).field
        == C.replace(
            C.get_preset("fast"),
            field={"dir_warmup_steps": 0, "color_basis": "rgb", "footprint": "off"},
        ).field
    )


def test_a_removed_training_term_is_dropped_on_load_and_said_when_it_was_on(caplog):
    d = C.to_dict(C.get_preset("fast"))
    d["sampling"]["sparsity_weight"] = 0.0  # written by a version that had the term, off
    with caplog.at_level("WARNING"):
        assert C.from_dict(json.loads(json.dumps(d)), where="run/config.json") == C.get_preset(
            "fast"
        )
    assert not caplog.records
    d["sampling"]["sparsity_weight"] = 0.01
    with caplog.at_level("WARNING"):
        assert C.from_dict(d, where="run/config.json") == C.get_preset("fast")
    assert "run/config.json" in caplog.text and "sparsity_weight" in caplog.text
    d["sampling"]["sparsity_wieght"] = 0.0  # any other unknown key is still refused
    with pytest.raises(ConfigError, match="sparsity_wieght"):
        C.from_dict(d)


@pytest.mark.parametrize(
    "field,match",
    [
        ({"kind": "mlp", "widht": 64}, r"field\.widht"),  # a typo
        (
            {"kind": "hashgrid", "pos_freqs": 5},
            r"field\.pos_freqs",
        ),  # the other kind's key, new layout
        ({"kind": "hashgrid", "levels": "many"}, r"field\.levels must be an integer"),
        ({"kind": "nerfacto"}, r"field\.kind must be one of"),
        ({"depth": 4.5}, r"field\.depth must be an integer"),
    ],
)
def test_from_dict_is_strict_about_the_field(field, match):
    d = C.to_dict(C.get_preset("paper"))
    d["field"] = field
    with pytest.raises(ConfigError, match=match):
        C.from_dict(d, where="run/config.json")


def test_from_dict_is_strict_elsewhere_and_names_the_file():
    d = C.to_dict(C.get_preset("paper"))
    d["train"]["iters"] = "many"
    with pytest.raises(ConfigError, match=r"run/config\.json: train\.iters must be an integer"):
        C.from_dict(d, where="run/config.json")
    d = C.to_dict(C.get_preset("paper"))
    d["sampling"]["n_corase"] = 3
    with pytest.raises(ConfigError, match=r"sampling\.n_corase"):
        C.from_dict(d)
    assert C.from_dict({"field": {"width": 32}}).field == C.MlpFieldConfig(
        width=32
    )  # kind defaults to mlp


def test_replace():
    cfg = C.replace(
        C.get_preset("paper"), field={"width": 64}, train={"iters": 10}, preset="x", adaptive=True
    )
    assert cfg.field.width == 64 and cfg.train.iters == 10 and cfg.preset == "x" and cfg.adaptive
    with pytest.raises(ConfigError, match=r"'pos_freqs'\] is not a setting of HashGridFieldConfig"):
        C.replace(C.get_preset("fast"), field={"pos_freqs": 5})
    with pytest.raises(ConfigError, match="not a section"):
        C.replace(C.get_preset("fast"), fields={"levels": 4})
    # A change of kind: the new kind's defaults plus the changes.
    grid = C.replace(C.get_preset("paper"), field={"kind": "hashgrid", "levels": 4})
    assert grid.field == C.HashGridFieldConfig(levels=4)


def _train_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(["data", "--out", "/nonexistent/run", *argv])


def test_ablation_flags():
    cfg = cli.config_from_args(
        _train_args(
            "--preset",
            "paper",
            "--no-pe",
            "--no-view-dependence",
            "--no-hierarchical",
            "--pos-freqs",
            "5",
            "--n-coarse",
            "16",
            "--n-fine",
            "32",
            "--n-train-images",
            "7",
        )
    )
    assert cfg.field == C.MlpFieldConfig(
        pos_freqs=5, positional_encoding=False, view_dependence=False
    )
    assert (cfg.sampling.n_coarse, cfg.sampling.n_fine, cfg.sampling.hierarchical) == (
        16,
        32,
        False,
    )
    assert cfg.data.n_train_images == 7
    fast = cli.config_from_args(
        _train_args("--preset", "fast", "--no-pe", "--no-view-dependence", "--no-hierarchical")
    )
    assert not (
        fast.field.positional_encoding or fast.field.view_dependence or fast.sampling.hierarchical
    )
    with pytest.raises(ConfigError, match="pos_freqs"):  # the hash grid has no frequencies to set
        cli.config_from_args(_train_args("--preset", "fast", "--pos-freqs", "5"))


FIGURES = [
    r"\d(\.\d+)?\s*s/step",  # seconds per step
    r"\d(\.\d+)?\s*x\s+(faster|slower)",  # speed-ups
    r"\d(\.\d+)?\s*dB after",  # PSNR after a time budget
    r"(?i)\bmeasured\b[^\n]*\d",  # "measured ... <figure>"
]


def test_no_measured_figures_in_the_code():
    """Timings and PSNRs depend on the machine: they belong to docs/results/ and bench output,
    not to code."""
    found = []
    for path in sorted(Path(nerf.__file__).parent.glob("*.py")):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if any(re.search(f, line) for f in FIGURES):
                found.append(f"{path.name}:{i}: {line.strip()}")
    assert found == []
