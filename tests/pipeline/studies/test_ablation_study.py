import dataclasses
import json

import pytest

from nerf import config as C
from pipeline.commands.main import main as nerflab_main
from pipeline.studies import ablation_study as ablation


def _nerflab_ablation(argv):
    return nerflab_main(["ablation", *argv])


# Two-row budget of the end-to-end test: 32x32 renders, 16x16 training images, 3 steps per row.
TINY = ablation.Protocol(
    res=32,
    downscale=2,
    views=12,
    steps=3,
    batch=64,
    seeds=2,
    test_views=1,
    scenes=("sphere",),
    width=16,
    depth=2,
    n_coarse=4,
    n_fine=4,
)


def test_rows_map_to_the_paper_switches():
    p = ablation.PROTOCOLS["quick"]
    cfg = {r: ablation.paper_row_config(r, p, 28) for r in ablation.ROWS}
    full = cfg["Complete Model"]
    assert (
        full.field.positional_encoding and full.field.view_dependence and full.sampling.hierarchical
    )
    assert not cfg["No Pos. Encoding"].field.positional_encoding
    assert not cfg["No View Dependence"].field.view_dependence
    nh = cfg["No Hierarchical"].sampling
    assert not nh.hierarchical and nh.n_coarse == full.sampling.n_coarse + full.sampling.n_fine
    a = cfg["No PE, VD, H"]
    assert not (a.field.positional_encoding or a.field.view_dependence or a.sampling.hierarchical)
    assert (
        cfg["Far Fewer Images"].data.n_train_images == 7
        and cfg["Fewer Images"].data.n_train_images == 14
    )
    assert (
        cfg["Fewer Frequencies"].field.pos_freqs == 5
        and cfg["More Frequencies"].field.pos_freqs == 15
    )
    # The same budget for every row.
    assert len({(c.train.iters, c.train.batch_rays, c.data.downscale) for c in cfg.values()}) == 1
    fast = {r: ablation.fast_row_config(r, p, 28) for r in ablation.ROWS}
    assert fast["Fewer Frequencies"].field.finest_resolution == 32
    assert not fast["No Hierarchical"].sampling.hierarchical


def test_orderings_call_ties_within_noise():
    psnr = {r: 25.0 for r in ablation.ROWS}
    psnr["Complete Model"] = 25.05
    o = {x["claim"]: x["verdict"] for x in ablation.orderings(psnr, noise=0.2)}
    assert o["the complete model is best"] == "tie"
    psnr["Complete Model"] = 27.0
    psnr["Far Fewer Images"] = 22.0
    o = {x["claim"]: x["verdict"] for x in ablation.orderings(psnr, noise=0.2)}
    assert o["the complete model is best"] == "holds"
    assert o["fewer images cost more than fewer frequencies (25 images < L = 5)"] == "holds"
    assert C.get_preset("paper").field.pos_freqs == 10


@pytest.mark.parametrize(
    "setting, value",
    [
        ("steps", 4),
        ("batch", 128),
        ("width", 32),
        ("depth", 3),
        ("n_coarse", 8),
        ("n_fine", 8),
        ("downscale", 4),
    ],
)
@pytest.mark.parametrize("model", ["paper", "fast"])
def test_a_finished_row_is_retrained_when_its_protocol_changes_it(setting, value, model):
    make = ablation.paper_row_config if model == "paper" else ablation.fast_row_config
    changed = dataclasses.replace(TINY, **{setting: value})
    for row in ("Complete Model", "No Hierarchical"):
        key = ablation.row_key(make(row, TINY, 8), "synth-fp", TINY.test_views)
        assert ablation.row_key(make(row, TINY, 8), "synth-fp", TINY.test_views) == key  # stable
        moved = ablation.row_key(make(row, changed, 8), "synth-fp", changed.test_views)
        # The fast model has no MLP size or N_c / N_f to change,
        # and takes at least 1024 rays per step.
        unused = model == "fast" and setting in ("batch", "width", "depth", "n_coarse", "n_fine")
        assert (moved == key) == unused, (row, setting)


def test_row_key_follows_the_dataset_and_the_test_count():
    cfg = ablation.paper_row_config("Complete Model", TINY, 8)
    key = ablation.row_key(cfg, "synth-fp", 1)
    assert ablation.row_key(cfg, "another-synth-fp", 1) != key  # res, views: a re-rendered dataset
    assert ablation.row_key(cfg, "synth-fp", 2) != key  # test_views


@pytest.mark.slow  # a real training run: make test-slow
def test_tiny_study_writes_table_and_resumes(tmp_path, monkeypatch):
    """A two-row-budget study end to end: Markdown + JSON written; a rerun reuses finished rows."""
    monkeypatch.setitem(ablation.PROTOCOLS, "tiny", TINY)
    res = ablation.run_study(tmp_path, "tiny", models=("paper",), log=lambda *_: None)
    table = (tmp_path / "table.md").read_text()
    for row in ablation.ROWS:
        assert row in table
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["models"]["paper"]) == set(ablation.ROWS)
    assert len(saved["models"]["paper"]["Complete Model"]["sphere"]["seeds"]) == 2
    assert saved["settings"] == {
        **dataclasses.asdict(TINY),
        "scenes": ["sphere"],
    }  # the protocol, as before

    class Retrained(Exception):
        pass

    def no_training(*a, **k):
        raise Retrained

    monkeypatch.setattr(ablation, "train", no_training)  # the name the study calls
    again = ablation.run_study(tmp_path, "tiny", models=("paper",), log=lambda *_: None)
    assert (
        again["models"]["paper"]["Complete Model"]["mean"]
        == res["models"]["paper"]["Complete Model"]["mean"]
    )
    # A changed protocol changes the rows' fingerprints: the first row trains again.
    monkeypatch.setitem(ablation.PROTOCOLS, "tiny", dataclasses.replace(TINY, steps=TINY.steps + 1))
    with pytest.raises(Retrained):
        ablation.run_study(tmp_path, "tiny", models=("paper",), log=lambda *_: None)


def test_bad_arguments_fail_before_any_work(tmp_path, capsys):
    assert (
        _nerflab_ablation(["--quick", "--out", str(tmp_path / "a"), "--scenes", "default,nope"])
        == 2
    )
    assert "nope" in capsys.readouterr().err
    assert (
        _nerflab_ablation(["--quick", "--out", str(tmp_path / "b"), "--models", "paper,instant"])
        == 2
    )
    assert "instant" in capsys.readouterr().err
    assert not (tmp_path / "a" / "data").exists() and not (tmp_path / "b" / "data").exists()
