"""Training: loss decreases, bit-for-bit resume, NaN guard, checkpoints, CLIs on two layouts."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from nerf import config as C
from nerf import trainer as trainer_mod
from nerf.adaptive import probe as probe_mod
from nerf.adaptive import rules as adaptive_mod
from nerf.components.rays import render_view
from nerf.data.loader import load_dataset, ray_pool
from nerf.engine.rundir import RunDirError, RunExistsError, load_run
from nerf.engine.step import NonFiniteError, train_step
from nerf.trainer import build_model, train
from nerf.types import RayBatch
from pipeline.commands.main import main
from pipeline.core.conventions import Pinhole
from tests.helpers import SMALL_FAST, Killed, kill_at, tiny_mlp, to_blender_layout

TINY = C.replace(
    tiny_mlp(depth=3, width=48, color_width=32, pos_freqs=6, samples=16),
    train={
        "iters": 6,
        "batch_rays": 128,
        "ckpt_every": 3,
        "log_every": 1,
        "lr": 2e-3,
        "lr_final": 2e-4,
        "lr_decay_steps": 2000,
    },
)


@pytest.mark.slow  # a real training run: make test-slow
def test_training_decreases_loss_and_renders_a_recognisable_image(default_tiny, tmp_path):
    cfg = C.replace(
        TINY,
        train={
            "iters": 300,
            "ckpt_every": 0,
            "log_every": 10,
            "val_every": 150,
            "precision": "auto",
        },
    )
    res = train(cfg, default_tiny, tmp_path / "run")
    logs = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in logs if "loss" in r]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])
    # On a held-out view the model beats the best constant image and the background-only image.
    _, model, _, _ = load_run(tmp_path / "run")
    test = load_dataset(default_tiny, cfg.data).splits["test"]
    out = render_view(model, test.poses[0], test.cams[0], 1024)
    gt = test.images[0]
    mse = float(((out["rgb"].numpy() - gt) ** 2).mean())
    mse_bg = float(((1.0 - gt) ** 2).mean())
    mse_mean = float(((gt.mean((0, 1)) - gt) ** 2).mean())
    assert mse < 0.5 * min(mse_bg, mse_mean), (mse, mse_bg, mse_mean)
    # Where the object is, the model is opaque; where the background is, transparent.
    alpha = test.alphas[0]
    acc = out["opacity"].numpy()
    assert acc[alpha > 0.99].mean() > 0.7 and acc[alpha < 0.01].mean() < 0.3
    assert res.val_psnr is not None and res.val_psnr > 12


def kill_and_resume(cfg, data, tmp_path, kill_step, expect_checkpoint):
    """(uninterrupted result, resumed result, their final model states) for a run killed at
    ``kill_step``; ``expect_checkpoint`` must exist when the run is killed (the one the resume
    starts from)."""
    full = train(cfg, data, tmp_path / "full")
    with pytest.raises(Killed):
        train(cfg, data, tmp_path / "resumed", progress=kill_at(kill_step))
    assert (tmp_path / "resumed" / "checkpoints" / expect_checkpoint).exists()
    resumed = train(cfg, data, tmp_path / "resumed", resume=True)
    a = torch.load(tmp_path / "full" / "checkpoints" / "final.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "final.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert resumed.final_loss == full.final_loss
    return full, resumed, a


def test_killed_and_resumed_run_equals_uninterrupted(default_tiny, tmp_path):
    full, resumed, _ = kill_and_resume(
        TINY, default_tiny, tmp_path, kill_step=5, expect_checkpoint="step_0000003.pt"
    )
    assert resumed.steps == full.steps == 6
    steps = [
        json.loads(ln)["step"]
        for ln in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()
    ]
    assert steps == sorted(steps) and steps[-1] == 6 and len(steps) == len(set(steps))


def test_nan_step_is_caught_and_weights_untouched(default_tiny, tmp_path):
    data = load_dataset(default_tiny, TINY.data, splits=("train",))
    model = build_model(TINY, data)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    o, d, rgb = ray_pool(data.splits["train"])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    target = rgb[:64].clone()
    target[3, 1] = float("nan")  # a corrupt pixel
    g = torch.Generator()
    g.manual_seed(0)
    with pytest.raises(NonFiniteError, match="not applied"):
        train_step(model, opt, RayBatch(o[:64], d[:64]), target, g, 1e-3, None)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k])


def test_run_dir_errors(default_tiny, tmp_path):
    with pytest.raises(RunDirError, match="no checkpoint"):
        train(TINY, default_tiny, tmp_path / "none", resume=True)
    train(TINY, default_tiny, tmp_path / "run")
    with pytest.raises(RunExistsError, match="already holds a trained run; resume it"):
        train(TINY, default_tiny, tmp_path / "run")
    with pytest.raises(RunDirError, match="not a nerflab run"):
        load_run(tmp_path)


def test_train_cli_names_the_flags_for_an_occupied_run(default_tiny, tmp_path, capsys):
    run = tmp_path / "run"
    args = [
        "train",
        str(default_tiny),
        "--out",
        str(run),
        "--preset",
        "paper-small",
        "--iters",
        "2",
        "-q",
    ]
    assert main(args) == 0
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "already holds a trained run" in err and "--resume continues it" in err


def test_train_and_render_clis_on_synth_and_blender_layouts(default_tiny, tmp_path):
    bl = to_blender_layout(default_tiny, tmp_path / "blender")
    for name, data in (("synth", default_tiny), ("blender", bl)):
        run = tmp_path / f"run_{name}"
        rc = main(
            [
                "train",
                str(data),
                "--out",
                str(run),
                "--preset",
                "paper-small",
                "--iters",
                "4",
                "--batch-rays",
                "64",
                "--val-every",
                "0",
                "--n-coarse",
                "8",
                "--n-fine",
                "8",
                "-q",
            ]
        )
        assert rc == 0
        assert json.loads((run / "meta.json").read_text())["layout"] == (
            "nerflab" if name == "synth" else "blender"
        )
        out = tmp_path / f"render_{name}"
        assert main(["render", str(run), "--out", str(out), "--limit", "2", "-q"]) == 0
        assert len(list(out.glob("*.png"))) == 4 and len(list(out.glob("*.exr"))) == 2
        info = json.loads((out / "render.json").read_text())
        assert info["split"] == "test" and len(info["frames"]) == 2
    spiral = tmp_path / "spiral"
    assert (
        main(
            [
                "render",
                str(tmp_path / "run_synth"),
                "--path",
                "spiral",
                "--frames",
                "3",
                "--out",
                str(spiral),
                "-q",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in spiral.glob("spiral_*.png") if "opacity" not in p.name) == [
        "spiral_000.png",
        "spiral_001.png",
        "spiral_002.png",
    ]


def test_ablation_switches_change_the_model(default_tiny):
    data = load_dataset(default_tiny, TINY.data, splits=("train",))
    full = build_model(TINY, data)
    assert full.fine is not None
    no_h = build_model(C.replace(TINY, sampling={"hierarchical": False}), data)
    assert no_h.fine is None
    no_pe = build_model(C.replace(TINY, field={"positional_encoding": False}), data)
    assert no_pe.coarse.trunk[0].in_features == 3
    no_vd = build_model(C.replace(TINY, field={"view_dependence": False}), data)
    assert no_vd.coarse.d_dim == 0
    l5 = build_model(C.replace(TINY, field={"pos_freqs": 5}), data)
    assert l5.coarse.trunk[0].in_features == 3 + 3 * 2 * 5


def test_config_round_trip():
    for name, cfg in C.PRESETS.items():
        assert C.from_dict(C.to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown preset"):
        C.get_preset("nope")


def test_the_metrics_log_counts_the_samples_each_step_evaluated(default_tiny, tmp_path):
    """The MLP model evaluates a fixed count (coarse, then coarse + fine again); the fast field only
    what its occupancy grid keeps: more than none, and no more than its march takes along the box's
    diagonal."""
    train(TINY, default_tiny, tmp_path / "mlp")
    mlp = [json.loads(ln) for ln in (tmp_path / "mlp" / "metrics.jsonl").read_text().splitlines()]
    s = TINY.sampling
    assert [r["samples_per_ray"] for r in mlp if "loss" in r] == [
        2 * s.n_coarse + s.n_fine
    ] * TINY.train.iters
    fast = C.replace(
        SMALL_FAST,
        adaptive=False,
        sampling={"contraction": "off"},
        data={"appearance": "off"},
        train={"ckpt_every": 0},
    )
    train(fast, default_tiny, tmp_path / "fast")
    spr = [
        json.loads(ln)["samples_per_ray"]
        for ln in (tmp_path / "fast" / "metrics.jsonl").read_text().splitlines()
        if "loss" in ln
    ]
    assert len(spr) == 8 and all(0 < v <= 64 + 1 for v in spr)


def test_fast_model_resume_is_bit_for_bit(default_tiny, tmp_path):
    _, _, state = kill_and_resume(
        SMALL_FAST, default_tiny, tmp_path, kill_step=6, expect_checkpoint="step_0000004.pt"
    )
    assert "grid.occupied" in state  # the occupancy grid travels with the checkpoint


def test_resume_keeps_the_box_the_run_was_trained_in(default_tiny, tmp_path, monkeypatch):
    """A newer bounds rule (or another loader)
    must not move a resumed run's frame under its weights."""
    full = train(TINY, default_tiny, tmp_path / "full")
    with pytest.raises(Killed):
        train(TINY, default_tiny, tmp_path / "resumed", progress=kill_at(4))
    real = trainer_mod.load_dataset

    def other_box(*a, **k):
        d = real(*a, **k)
        return dataclasses.replace(d, box=d.box.padded(0.5), box_source="frustum")

    monkeypatch.setattr(trainer_mod, "load_dataset", other_box)
    resumed = train(TINY, default_tiny, tmp_path / "resumed", resume=True)
    assert resumed.final_loss == full.final_loss
    meta = json.loads((tmp_path / "resumed" / "meta.json").read_text())
    assert meta["box"] == json.loads((tmp_path / "full" / "meta.json").read_text())["box"]
    bounds = next((d for d in meta["decisions"] if d["name"] == "bounds"), None)
    assert bounds is None or bounds["value"]["source"] == "checkpoint"


PROBE_FAST = C.replace(
    C.get_preset("fast"),
    field={"levels": 4, "log2_table_size": 12, "hidden_width": 16},
    sampling={"march_steps": 64, "occupancy_resolution": 16},
    train={"iters": 2, "batch_rays": 256, "val_every": 0, "ckpt_every": 0},
)


def test_view_dependence_of_foreign_data_is_measured_by_the_probe(
    default_tiny, tmp_path, monkeypatch
):
    monkeypatch.setattr(probe_mod, "PROBE_STEPS", 20)
    bl = to_blender_layout(default_tiny, tmp_path / "bl")  # no meta: no material information
    train(PROBE_FAST, bl, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    vd = next(d for d in meta["decisions"] if d["name"] == "view_dependence")
    assert isinstance(vd["value"], bool) and "held-out training views" in vd["reason"]
    assert (
        json.loads((tmp_path / "run" / "config.json").read_text())["field"]["view_dependence"]
        is vd["value"]
    )
    # with synth's materials known (diffuse), there is no probe
    train(PROBE_FAST, default_tiny, tmp_path / "meta_run")
    meta = json.loads((tmp_path / "meta_run" / "meta.json").read_text())
    assert (
        "diffuse" in next(d for d in meta["decisions"] if d["name"] == "view_dependence")["reason"]
    )


def test_probe_scores_both_fits_on_the_same_held_out_views(default_tiny, monkeypatch):
    monkeypatch.setattr(probe_mod, "PROBE_STEPS", 10)
    data = load_dataset(default_tiny, PROBE_FAST.data, splits=("train",))
    a = probe_mod.probe_view_dependence(PROBE_FAST, data)
    b = probe_mod.probe_view_dependence(PROBE_FAST, data)
    assert (
        a == b and all(np.isfinite(a[:2])) and "held-out training views" in a[2]
    )  # deterministic, finite


@pytest.mark.parametrize(
    "march, factor, expected",
    [(384, 4, 96), (384, 13, 64), (384, 1, 384), (48, 4, 48), (385, 4, 97)],
)
def test_probe_marches_as_coarsely_as_its_downscaled_pixels_allow(march, factor, expected):
    assert probe_mod.probe_march_steps(march, factor) == expected


def test_the_probe_images_shrink_until_their_pixels_fit_the_ray_budget(monkeypatch):
    monkeypatch.setattr(probe_mod, "PROBE_MAX_RAYS", 100_000)
    phone = Pinhole(1500.0, 1500.0, 540.0, 960.0, 1080, 1920)  # 256 px: 135 x 240 pixels
    assert probe_mod.probe_side([phone] * 3) == 256  # 3 x 32400 <= 100000
    assert probe_mod.probe_side([phone] * 4) == 128  # 4 x 32400 > 100000
    assert probe_mod.probe_side([phone] * 100) == probe_mod.PROBE_MARCH_SIDE  # never below


def test_the_probe_fits_use_the_coarser_march(default_tiny, monkeypatch):
    monkeypatch.setattr(probe_mod, "PROBE_STEPS", 2)
    monkeypatch.setattr(probe_mod, "PROBE_SIDE", 16)
    monkeypatch.setattr(probe_mod, "PROBE_MARCH_SIDE", 16)  # the 32 px views march as if halved
    seen, make = [], probe_mod.make_model
    monkeypatch.setattr(
        probe_mod,
        "make_model",
        lambda cfg, *a: seen.append(cfg.sampling.march_steps) or make(cfg, *a),
    )
    cfg = C.replace(PROBE_FAST, sampling={"march_steps": 200})
    data = load_dataset(default_tiny, cfg.data, splits=("train",))
    *_, what = probe_mod.probe_view_dependence(cfg, data)
    assert seen == [100, 100] and "100 marching steps" in what


def test_probe_holds_out_whole_views_when_it_can():
    held, what = probe_mod.probe_split(12)
    assert held == [2, 6, 10] and what == "3 held-out training views"
    assert probe_mod.probe_split(2) == ([], "held-out training pixels")  # none to spare


REFIT_FAST = C.replace(
    C.get_preset("fast"),
    field={
        "levels": 6,
        "log2_table_size": 14,
        "hidden_width": 16,
        "dir_warmup_steps": 0,
        "color_basis": "rgb",
    },
    sampling={
        "march_steps": 128,
        "occupancy_resolution": 32,
        "occupancy_update_every": 4,
        "occupancy_warmup": 4,
        "distortion": "off",
    },
    data={"background": "white"},
    # RGB colour head, linear loss, no chroma weight, no distortion loss: each changes how fast
    # a faint fog over the white background fades, and with the presets' settings this 160-step
    # refit came out 0.72-0.77x the loose box instead of < 0.7x (the refit mechanism is what is
    # tested here, not the presets)
    train={
        "loss_space": "linear",
        "chroma_weight": 1.0,
        "iters": 160,
        "batch_rays": 256,
        "val_every": 0,
        "ckpt_every": 40,
        "log_every": 10,
    },
)


def _loose_box(monkeypatch, pad: float):
    """The loader gives the true box padded by ``pad`` on each side,
    as if from the cameras' frustum."""
    real = trainer_mod.load_dataset

    def loose(*a, **k):
        d = real(*a, **k)
        return dataclasses.replace(
            d, box=d.box.padded(pad), box_source="frustum", box_reason="test: loose"
        )

    monkeypatch.setattr(trainer_mod, "load_dataset", loose)


@pytest.mark.slow  # two short fast-field trainings and a resume: make test-slow
def test_loose_box_is_refitted_once_around_the_object_and_resumes_there(
    default_tiny, tmp_path, monkeypatch
):
    _loose_box(monkeypatch, 1.0)  # 3x the true side
    truth = json.loads((default_tiny / "transforms.json").read_text())["aabb"]
    full, resumed, _ = kill_and_resume(
        REFIT_FAST, default_tiny, tmp_path, kill_step=130, expect_checkpoint="step_0000120.pt"
    )
    for name in ("full", "resumed"):
        meta = json.loads((tmp_path / name / "meta.json").read_text())
        refits = [d for d in meta["decisions"] if d["name"] == "box_refit"]
        assert len(refits) == 1 and refits[0]["value"], refits  # once, and kept across the resume
        before, after = refits[0]["before"], refits[0]["after"]
        assert np.all(np.array(after["lo"]) <= truth[0]) and np.all(
            np.array(after["hi"]) >= truth[1]
        )
        assert (
            np.ptp(np.array([after["lo"], after["hi"]]), 0).max()
            < 0.7 * np.ptp(np.array([before["lo"], before["hi"]]), 0).max()
        )
        assert meta["box"] == after
        bounds = next(d for d in meta["decisions"] if d["name"] == "bounds")
        assert bounds["value"]["source"] in ("refit", "checkpoint")
    ck = torch.load(tmp_path / "resumed" / "checkpoints" / "final.pt", weights_only=False)
    assert [ck["scene"]["box_lo"], ck["scene"]["box_hi"]] == [after["lo"], after["hi"]]


def test_no_refit_of_an_aabb_or_a_visible_environment(default_tiny, tmp_path, monkeypatch):
    cfg = C.replace(REFIT_FAST, train={"iters": 8})
    train(cfg, default_tiny, tmp_path / "aabb")
    meta = json.loads((tmp_path / "aabb" / "meta.json").read_text())
    refit = next(d for d in meta["decisions"] if d["name"] == "box_refit")
    assert not refit["value"] and "aabb is trusted" in refit["reason"]
    _loose_box(monkeypatch, 1.0)
    monkeypatch.setattr(
        adaptive_mod, "background", lambda data: ("learned", "test: the environment is visible")
    )
    train(cfg, default_tiny, tmp_path / "env")
    meta = json.loads((tmp_path / "env" / "meta.json").read_text())
    refit = next(d for d in meta["decisions"] if d["name"] == "box_refit")
    assert not refit["value"] and "environment is visible" in refit["reason"]


def test_the_srgb_loss_is_the_squared_error_of_the_encoded_colours_and_the_psnr_stays_linear():
    from nerf.components.colour import srgb_from_linear_tensor as srgb_from_linear
    from nerf.components.volume import Composite
    from nerf.models.vanilla import RenderResult

    class Constant(torch.nn.Module):  # renders one colour; its loss is known in closed form
        def __init__(self):
            super().__init__()
            self.c = torch.nn.Parameter(torch.tensor([0.02, 0.2, 0.8]))

        def forward(self, rays, generator=None, train=False):
            rgb = self.c.expand(rays.origins.shape[0], 3)
            z = torch.zeros(rgb.shape[0], 1)
            return RenderResult(Composite(rgb, z, z, z), None, 1.0)

    target = torch.tensor([[0.01, 0.25, 0.7]]).expand(8, 3)
    rays = RayBatch(torch.zeros(8, 3), torch.ones(8, 3))
    for space in ("linear", "srgb"):
        m = Constant()
        opt = torch.optim.SGD(m.parameters(), lr=0.0)
        res = train_step(m, opt, rays, target, torch.Generator(), 0.0, None, loss_space=space)
        c = m.c.detach()
        want = (
            ((srgb_from_linear(c) - srgb_from_linear(target[0])) ** 2).mean()
            if space == "srgb"
            else ((c - target[0]) ** 2).mean()
        )
        assert res.loss == pytest.approx(want.item(), rel=1e-6)
        assert res.psnr == pytest.approx(
            -10 * np.log10(((c - target[0]) ** 2).mean().item()), rel=1e-6
        )


def test_non_finite_gradients_names_the_bad_parameters_only():
    from nerf.engine.step import non_finite_gradients

    ok, nan, inf, big = (torch.nn.Parameter(torch.zeros(4)) for _ in range(4))
    ok.grad = torch.ones(4)
    nan.grad = torch.tensor([0.0, float("nan"), 1.0, 2.0])
    inf.grad = torch.tensor([float("-inf"), 0.0, 0.0, 0.0])
    big.grad = torch.full((4,), 3e38)  # every element finite, the sum overflows: not an error
    assert non_finite_gradients([("ok", ok), ("big", big)]) == []
    assert non_finite_gradients([("ok", ok), ("nan", nan), ("big", big), ("inf", inf)]) == [
        "nan",
        "inf",
    ]
    assert non_finite_gradients([("none", torch.nn.Parameter(torch.zeros(1)))]) == []


def test_a_first_kernel_build_is_not_charged_to_the_time_budget(
    default_tiny, tmp_path, monkeypatch
):
    # A new CPU compiles the fused kernels on first use (tens of seconds): a 2-minute budget must
    # not lose them. The build runs before the clock starts, so training seconds exclude it, and
    # the setup that a capped run's time cap covers excludes it too.
    import time

    calls = []

    def prepare(device):  # a build of 1.5 s, which it reports as kernels.prepare does
        calls.append(device)
        time.sleep(1.5)
        return 1.5

    monkeypatch.setattr(trainer_mod.kernels, "prepare", prepare)
    started, runs = trainer_mod.start_run, []

    def start_run(*a):
        t0 = time.perf_counter()
        runs.append((started(*a), time.perf_counter() - t0))
        return runs[-1][0]

    monkeypatch.setattr(trainer_mod, "start_run", start_run)
    fast = C.replace(
        C.get_preset("fast"),
        field={"levels": 4, "log2_table_size": 12, "hidden_width": 16},
        sampling={"march_steps": 32, "occupancy_resolution": 16},
        train={"iters": 2, "batch_rays": 64, "val_every": 0, "ckpt_every": 0, "log_every": 1},
    )
    res = train(fast, default_tiny, tmp_path / "run")
    assert len(calls) == 1
    assert res.seconds < 1.5
    assert json.loads((tmp_path / "run" / "meta.json").read_text())["train_seconds"] < 1.5
    run, wall = runs[0]
    assert 0 < run.setup_seconds <= wall - 1.5  # nor to the setup that a time cap covers


@pytest.mark.parametrize(
    "gains, on, pairs",
    [((1.0, 0.9), True, 2), ((1.0, 0.2), False, 2), ((-2.0, 3.0), False, 1), ((0.4,), False, 1)],
)
def test_view_dependence_needs_the_margin_with_every_seed(monkeypatch, gains, on, pairs):
    from nerf.adaptive.rules import Decision

    calls = []

    def probe(cfg, data, seed=0, depth=None):
        calls.append(seed)
        return 20.0 + gains[len(calls) - 1], 20.0, "3 held-out training views"

    monkeypatch.setattr(probe_mod, "probe_view_dependence", probe)
    monkeypatch.setattr(probe_mod, "PROBE_SEEDS", (0, 1)[: max(len(gains), 1)])
    d = probe_mod.settle_view_dependence(PROBE_FAST, None, Decision("view_dependence", None, "x"))
    assert d.value is on and calls == list(range(pairs))
    assert d.reason.count("seed ") == pairs and ("-> on" if on else "-> off") in d.reason
