"""The Makefile: ``make help`` lists every target and variable, the pipeline passes its variables on
every path, and the targets on a trained run share one rule. Dry runs only (``make -n``)."""

from __future__ import annotations

import re
import subprocess

import pytest

from pipeline.commands.main import build_parser
from pipeline.orchestrate.runner import scene_views
from tests.test_docs_commands import NEEDS_MAKE, ROOT, dry_run, make_env, nerflab_commands

pytestmark = NEEDS_MAKE

MAKEFILE = (ROOT / "Makefile").read_text()
TARGETS = re.findall(r"^([a-z][a-z0-9%-]*):(?!=)", MAKEFILE, re.M)
USER_VARIABLES = re.findall(r"^([A-Z_]+) \?=", MAKEFILE, re.M)
INTERNAL = set(re.findall(r"^([A-Z_]+) :?=", MAKEFILE, re.M)) | {"MAKE", "MAKEFILE_LIST"}


def make_help() -> list[str]:
    done = subprocess.run(
        ["make", "--no-print-directory", "help"],
        cwd=ROOT,
        env=make_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def one_command(*words: str) -> list[str]:
    """The words of the only ``nerflab`` command ``make -n words`` prints (after the venv's)."""
    done = dry_run(list(words))
    assert done.returncode == 0, done.stderr
    commands = nerflab_commands(done.stdout)
    assert commands, done.stdout
    return commands[-1].split()


def option(words: list[str], name: str) -> str | None:
    return words[words.index(name) + 1] if name in words else None


def test_make_help_lists_every_target_and_variable_on_one_line_from_its_comment():
    lines = make_help()
    documented = re.findall(r"^## (.*)\n([^\n]*)", MAKEFILE, re.M)
    by_name = {re.split(r"[ :?]", defined)[0]: text for text, defined in documented}
    for name in TARGETS:
        rows = [r for r in lines if r.split()[:1] == [name]]
        assert len(rows) == 1, f"make help: target {name} on {len(rows)} lines"
        assert rows[0].endswith(by_name[name]), rows[0]
    for name in USER_VARIABLES:
        rows = [r for r in lines if r.strip().startswith(f"{name}=")]
        assert len(rows) == 1, f"make help: variable {name} on {len(rows)} lines"
        assert rows[0].endswith(by_name[name]), rows[0]
    assert {"pipeline", "test", "help", "batch-%"} <= set(TARGETS)


def test_every_variable_the_makefile_reads_is_one_a_user_can_set_and_read_about():
    read = set(re.findall(r"\$[({]([A-Z_]+)[)}]", MAKEFILE)) | set(
        re.findall(r"\$\(origin ([A-Z_]+)\)", MAKEFILE)
    )
    assert read - INTERNAL - set(USER_VARIABLES) == set()


PIPELINE_VARIABLES = (
    "PRESET=balanced",
    "ITERS=5",
    "MINUTES=2",
    "SEED=3",
    "VIDEOS=0",
    "FORCE=1",
)


@pytest.mark.parametrize(
    "source", [(), ("IMAGES=photos",), ("VIDEO=walk.mp4",)], ids=["scene", "images", "video"]
)
def test_make_pipeline_passes_its_variables_on_every_path(source):
    words = one_command("pipeline", *source, *PIPELINE_VARIABLES)
    assert words[0] == "run"
    assert option(words, "--preset") == "balanced"
    assert option(words, "--iters") == "5" and option(words, "--minutes") == "2"
    assert option(words, "--seed") == "3"
    assert "--no-videos" in words and "--force" in words


@pytest.mark.parametrize("target", ["render", "video", "view", "export"])
@pytest.mark.parametrize(
    "extra, run",
    [
        ((), "runs/default/nerf-fast-colmap"),  # the pipeline's run
        (("PRESET=balanced", "POSES=true"), "runs/default/nerf-balanced-true"),
        (("RUN=runs/default/nerf-paper-small/",), "runs/default/nerf-paper-small"),  # make train's
    ],
)
def test_the_targets_on_a_trained_run_read_RUN_and_write_beside_it(target, extra, run):
    words = one_command(target, *extra)
    assert words[1] == run
    outputs = [w for w in words[2:] if w.startswith("runs/")]
    name = run.split("/nerf-")[1]
    for out in outputs:
        assert out.startswith("runs/default/") and name in out, out
    assert target == "view" or outputs


def test_make_train_trains_on_the_true_cameras_and_says_so():
    words = one_command("train")
    assert words[:2] == ["train", "runs/default/data"]
    (row,) = [r for r in make_help() if r.split()[:1] == ["train"]]
    assert "true cameras" in row.lower()


def test_make_pose_writes_where_the_docs_say():
    words = one_command("pose")
    assert option(words, "--out") == "runs/default/pose-global"
    assert "runs/default/pose-global" in (ROOT / "docs" / "pose.md").read_text()
    assert "OUT/pose-MAPPER" in (ROOT / "docs" / "make.md").read_text()


@pytest.mark.parametrize(
    "target, command", [("bench-nerf", "bench-speed"), ("bench-roofline", "roofline")]
)
def test_quick_and_json_reach_the_benchmarks(target, command):
    words = one_command(target, "QUICK=1", "JSON=out.json")
    assert words[0] == command and "--quick" in words and option(words, "--json") == "out.json"
    assert "--quick" not in one_command(target)


def test_make_pipeline_unset_is_nerflab_run_with_its_defaults():
    """A variable left unset leaves its flag out, so ``make pipeline`` and ``nerflab run
    --scene default`` are the same run (and reuse each other's steps)."""
    made = vars(build_parser().parse_args(one_command("pipeline")))
    plain = vars(build_parser().parse_args(["run", "--scene", "default"]))
    assert made.pop("out") == "runs/default" and plain.pop("out") in (None, "runs/default")
    assert made.pop("views") == scene_views("default") and plain.pop("views") in (None, 40)
    assert made == plain
