"""Stale steps are never trusted (issue 30, item 4): ``nerflab run`` and batches reuse a step's
output only when it is complete and was made from today's inputs and arguments.

The steps are stood in for by a fake ``subprocess.call`` that writes each step's marker (the real
steps are tested elsewhere); what is checked is which steps run, which are refused, and what the
refusal says and leaves behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.commands.main import main
from pipeline.core.errors import EXIT_USER_ERROR, NerflabError
from pipeline.orchestrate import runner as R
from pipeline.orchestrate import scene_batch as B
from pipeline.orchestrate.step_record import RECORD


def _out_of(args: list[str]) -> Path:
    return Path(args[args.index("--out") + 1])


def fake_step(args: list[str]) -> None:
    """Write what the step ``args`` (a nerflab command line) leaves when it succeeds."""
    name, out = args[0], _out_of(args)
    out.mkdir(parents=True, exist_ok=True)
    if name == "synth":
        marker = out / ("truth/meta.json" if "capture" in args else "meta.json")
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"complete": True, "args": args}))
    elif name == "frames":
        (out / "frames.json").write_text(json.dumps({"args": args}))
    elif name == "pose":
        (out / "meta.json").write_text(json.dumps({"complete": True}))
    elif name == "train":
        (out / "checkpoints").mkdir(exist_ok=True)
        (out / "checkpoints" / "final.pt").write_text(" ".join(args))
        (out / "meta.json").write_text(json.dumps({"complete": True}))
    elif name == "eval":
        (out / "metrics.json").write_text("{}")


@pytest.fixture
def calls(monkeypatch):
    """The nerflab command lines ``nerflab run`` started, each done by :func:`fake_step`."""
    seen: list[list[str]] = []

    def call(argv):
        args = list(argv[3:])  # python -m pipeline.commands ARGS
        seen.append(args)
        fake_step(args)
        return 0

    monkeypatch.setattr(R.subprocess, "call", call)
    return seen


def names(calls: list[list[str]]) -> list[str]:
    return [a[0] for a in calls]


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_rerun_with_the_same_inputs_reuses_every_step(tmp_path, calls, capsys):
    assert R.run_pipeline("default", "fast", "colmap", tmp_path / "x", 32, 4, 1) == 0
    assert names(calls) == ["synth", "pose", "train", "eval"]
    assert all(
        (tmp_path / "x" / d / RECORD).is_file() for d in ("data", "pose", "nerf-fast-colmap")
    )
    calls.clear()
    assert R.run_pipeline("default", "fast", "colmap", tmp_path / "x", 32, 4, 1) == 0
    assert calls == [] and capsys.readouterr().out.count("up to date") == 4


def test_another_video_into_the_same_out_is_refused_naming_it(tmp_path, calls, capsys):
    video, out = tmp_path / "A.mp4", tmp_path / "X"
    video.write_bytes(b"video A")
    assert main(["run", "--video", str(video), "--out", str(out)]) == 0
    before, calls[:] = snapshot(out), []
    video.write_bytes(b"video B, another capture under the same name")
    capsys.readouterr()
    assert main(["run", "--video", str(video), "--out", str(out)]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert err.startswith("nerflab run: error: ") and f"input {video} changed" in err
    assert "frames step" in err and "--force" in err
    assert calls == [] and snapshot(out) == before  # nothing ran, nothing was touched


def test_force_redoes_the_changed_step_and_every_step_after_it(tmp_path, calls):
    video, out = tmp_path / "A.mp4", tmp_path / "X"
    video.write_bytes(b"video A")
    assert main(["run", "--video", str(video), "--out", str(out)]) == 0
    video.write_bytes(b"video B")
    (out / "nerf-fast-colmap" / "checkpoints" / "step_0000010.pt").write_text("A's")
    calls.clear()
    assert main(["run", "--video", str(video), "--out", str(out), "--force"]) == 0
    assert names(calls) == ["frames", "pose", "train", "eval"]
    assert "--resume" not in calls[2]  # the old run was discarded, not resumed
    assert not (out / "nerf-fast-colmap" / "checkpoints" / "step_0000010.pt").exists()


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (["--frames", "30"], "--frames 30 (was --frames 48)"),
        (["--iters", "7"], "--iters 7 (was no --iters)"),
    ],
)
def test_changed_arguments_are_refused_naming_them(tmp_path, calls, capsys, change, named):
    video, out = tmp_path / "A.mp4", tmp_path / "X"
    video.write_bytes(b"video A")
    assert main(["run", "--video", str(video), "--out", str(out)]) == 0
    calls.clear()
    capsys.readouterr()
    assert main(["run", "--video", str(video), "--out", str(out), *change]) == EXIT_USER_ERROR
    assert named in capsys.readouterr().err and calls == []


def test_another_res_or_scene_is_refused_at_synth(tmp_path, calls, capsys):
    out = tmp_path / "x"
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1) == 0
    calls.clear()
    with pytest.raises(R.StaleStepError, match=r"--res 64 \(was --res 32\)"):
        R.run_pipeline("default", "fast", "colmap", out, 64, 4, 1)
    with pytest.raises(R.StaleStepError, match=r"--scene glossy \(was --scene default\)"):
        R.run_pipeline("glossy", "fast", "colmap", out, 32, 4, 1)
    assert calls == []


def test_another_preset_reuses_the_shared_steps_and_trains_its_own_run(tmp_path, calls):
    out = tmp_path / "x"
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1) == 0
    calls.clear()
    assert R.run_pipeline("default", "balanced", "colmap", out, 32, 4, 1) == 0
    assert names(calls) == ["train", "eval"] and _out_of(calls[0]).name == "nerf-balanced-colmap"


def test_changed_photos_are_refused_at_the_pose_step(tmp_path, calls):
    photos, out = tmp_path / "photos", tmp_path / "x"
    photos.mkdir()
    (photos / "a.jpg").write_bytes(b"a")
    assert R.run_capture(images=photos, out=out) == 0
    (photos / "b.jpg").write_bytes(b"b")  # one more photo
    calls.clear()
    with pytest.raises(R.StaleStepError, match=f"input {photos} changed"):
        R.run_capture(images=photos, out=out)
    assert calls == []


def test_an_output_without_a_record_is_not_trusted(tmp_path, calls):
    """An older nerflab or the old ``make pipeline`` left complete outputs with no record."""
    out = tmp_path / "x"
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1) == 0
    for rec in out.rglob(RECORD):
        rec.unlink()
    calls.clear()
    with pytest.raises(R.StaleStepError, match="no record of what made it"):
        R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1)
    assert calls == []
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1, force=True) == 0
    assert names(calls) == ["synth", "pose", "train", "eval"] and "--force" in calls[0]


def test_an_interrupted_resume_is_resumed_and_the_eval_after_it_redone(tmp_path, calls):
    """meta.json says incomplete while an older final.pt remains: train is not skipped."""
    out = tmp_path / "x"
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1) == 0
    meta = out / "nerf-fast-colmap" / "meta.json"
    meta.write_text(json.dumps({"complete": False}))  # a resume was killed
    calls.clear()
    assert R.run_pipeline("default", "fast", "colmap", out, 32, 4, 1) == 0
    assert names(calls) == ["train", "eval"] and calls[0][-1] == "--resume"


def test_a_batch_refuses_a_stale_step_before_any_work_and_records_what_it_ran(tmp_path, calls):
    out = tmp_path / "b"
    assert R.run_pipeline("default", "fast", "colmap", out / "default", 32, 4, 1) == 0
    with pytest.raises(NerflabError, match=r"--res 64 \(was --res 32\)"):
        B.pipeline_jobs(["default"], ["fast"], "colmap", out, res=64, views=4, spp=1)
    jobs = {j.name: j for j in B.pipeline_jobs(["default"], ["fast"], "colmap", out, 32, 4, 1)}
    assert all(j.done() for j in jobs.values())
    with pytest.raises(NerflabError, match=r"--iters 3 \(was no --iters\)"):
        B.pipeline_jobs(["default"], ["fast"], "colmap", out, 32, 4, 1, iters=3)
    jobs = {j.name: j for j in B.pipeline_jobs(["default"], ["balanced"], "colmap", out, 32, 4, 1)}
    train = jobs["default/train-balanced-colmap"]
    assert jobs["default/pose"].done() and not train.done()
    fake_step(list(train.argv[3:]))
    train.on_done()
    assert train.done() and not jobs["default/eval-balanced-colmap"].done()
