"""One CLI vocabulary over every subcommand (docs/cli.md, "Vocabulary"): positional input, --out
for the output, one flag per concept, -q/-v anywhere, --preset choices, defaults shown, help for
users, --version, pipeline order, and input checked before any progress bar."""

from __future__ import annotations

import argparse
import re
from collections import defaultdict

import pytest

from nerf.config import PRESETS
from pipeline.commands import main as cli
from pipeline.commands.args import shows_default

NAMES = [c[0] for c in cli.COMMANDS]
# what each subcommand reads, positionally (run, batch, the studies and benchmarks make their own)
POSITIONAL_INPUT = {
    "synth": "scene",
    "frames": "video",
    "pose": "data_dir",
    "train": "data_dir",
    "eval": "run_dir",
    "render": "run_dir",
    "export": "run_dir",
    "view": "run_dir",
    "summarize": "root",
    "geometry-table": "root",
}
# the required arguments of each subcommand that has some
REQUIRED = {
    "frames": ["v.mp4", "--out", "o"],
    "pose": ["d", "--out", "o"],
    "train": ["d", "--out", "o"],
    "eval": ["r", "--out", "o"],
    **{name: ["r"] for name in ("render", "export", "view", "summarize", "geometry-table")},
}
NO_OUT = {"view": "serves a page", "export": "two outputs: --mesh and --points"}
INTERNAL = [r"``", r":(class|func|mod|data|meth|attr):", r"\b(pipeline|nerf|synth)\.[a-z_]+\b"]
INTERNAL += ["TrainingFeed", "deepcopy", "Namespace"]


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def visible(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in p._actions
        if a.help is not argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)
    ]


def long_name(a: argparse.Action) -> str:
    return next(o for o in a.option_strings if o.startswith("--"))


def vocabulary_words() -> set[str]:
    return {w for flag, _ in cli.VOCABULARY for w in re.split(r"[ ,/]+", flag) if w[:1] == "-"}


def test_subcommands_come_in_pipeline_order():
    assert NAMES[:5] == ["synth", "frames", "pose", "train", "eval"]
    assert NAMES.index("run") > NAMES.index("view") and NAMES.index("batch") > NAMES.index("run")


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("nerflab ")


@pytest.mark.parametrize("name", NAMES)
def test_q_and_v_are_taken_before_and_after_every_subcommand(name):
    p = subparsers()[name]
    options = {o for a in p._actions for o in a.option_strings}
    assert {"-q", "--quiet", "-v", "--verbose"} <= options, name
    parse = cli.build_parser().parse_args
    args = REQUIRED.get(name, [])
    after, before = parse([name, *args, "-q", "-v"]), parse(["-v", "-q", name, *args])
    neither = parse([name, *args])
    assert (after.quiet, after.verbose) == (before.quiet, before.verbose) == (True, True)
    assert (neither.quiet, neither.verbose) == (False, False)


@pytest.mark.parametrize("name", NAMES)
def test_help_is_written_for_users(name):
    p = subparsers()[name]
    text = p.format_help()
    for pattern in INTERNAL:
        assert not re.search(pattern, text), (name, pattern, re.search(pattern, text))
    module = cli.COMMANDS[NAMES.index(name)][1]
    assert p.description == module.DESCRIPTION != module.__doc__  # not the developers' docstring
    missing = [a.dest for a in visible(p) if not a.help]
    assert not missing, f"{name}: options without help: {missing}"


@pytest.mark.parametrize("name", NAMES)
def test_every_default_is_shown_and_true(name):
    for a in visible(subparsers()[name]):
        if not shows_default(a):
            continue
        text = cli.HelpFormatter("x")._get_help_string(a) % {"default": a.default}
        assert "default" in text, (name, a.option_strings)
        stated = re.search(r"default:? ([^;)\s]+)", text)
        if stated and not stated.group(1).startswith(("the", "a", "on", "as")):
            d = a.default
            told = {str(d), ",".join(d) if isinstance(d, list) else str(d)}
            if isinstance(d, (int, float)) and not isinstance(d, bool):
                told.add(f"{d:g}")
            assert stated.group(1).rstrip(",") in told, (name, a.option_strings, text)


@pytest.mark.parametrize("name", NAMES)
def test_input_is_positional_and_output_is_out(name):
    p = subparsers()[name]
    flags = {o for a in visible(p) for o in a.option_strings}
    positionals = [a.dest for a in visible(p) if not a.option_strings]
    if name in POSITIONAL_INPUT:
        assert positionals[:1] == [POSITIONAL_INPUT[name]], (name, positionals)
    else:
        assert positionals == [], name
    assert ("--out" in flags) == (name not in NO_OUT), name


def test_the_same_flag_means_the_same_thing_everywhere():
    """A flag that two subcommands share is a word of the vocabulary, or comes from one helper
    (the same help text everywhere)."""
    helps: dict[str, dict[str, str]] = defaultdict(dict)
    for name, p in subparsers().items():
        for a in visible(p):
            if a.option_strings:
                helps[long_name(a)][name] = a.help
    words = vocabulary_words()
    differing = {
        flag: sorted(by)
        for flag, by in helps.items()
        if len(by) > 1 and flag not in words and len(set(by.values())) > 1
    }
    assert not differing, f"shared flags missing from VOCABULARY: {differing}"
    unknown = words - set(helps) - {"-q", "-v"}
    assert not unknown, f"VOCABULARY names flags no command has: {unknown}"


# the old name of a renamed flag and an argument list that shows it fills the new one
OLD_AND_NEW = {
    ("synth", "--scene"): (["synth", "--scene", "glossy"], ["synth", "glossy"], "scene"),
    ("render", "--max-side"): (["render", "r", "--max-side", "32"], ["render", "r", "--res", "32"]),
    ("view", "--moving-side"): (["view", "r", "--moving-side", "9"], ["view", "r", "--res", "9"]),
    ("export", "--resolution"): (
        ["export", "r", "--resolution", "40"],
        ["export", "r", "--grid-res", "40"],
    ),
    ("eval", "--geometry-resolution"): (
        ["eval", "r", "--out", "o", "--geometry-resolution", "0"],
        ["eval", "r", "--out", "o", "--grid-res", "0"],
    ),
    ("eval", "--force"): (
        ["eval", "r", "--out", "o", "--force"],
        ["eval", "r", "--out", "o", "--allow-other-data"],
    ),
}


@pytest.mark.parametrize("command, old, new", cli.RENAMED)
def test_renamed_flags_are_hidden_and_still_read(command, old, new):
    p = subparsers()[command]
    shown = {o for a in visible(p) for o in a.option_strings} | {
        a.metavar or a.dest.upper() for a in visible(p) if not a.option_strings
    }
    assert old not in shown and new in shown, (command, old, new)
    if (command, old) in OLD_AND_NEW:
        old_argv, new_argv, *_ = OLD_AND_NEW[(command, old)]
        parse = cli.build_parser().parse_args
        assert vars(parse(old_argv)) == vars(parse(new_argv)), (command, old)


def test_the_old_positional_output_of_the_tables_still_works(tmp_path, capsys):
    for command, table in (("summarize", "summary.md"), ("geometry-table", "geometry.md")):
        old, new = tmp_path / f"{command}-old", tmp_path / f"{command}-new"
        old.mkdir(), new.mkdir()
        assert cli.main([command, str(tmp_path / "nothing"), str(old)]) == 1  # no eval found
        assert cli.main([command, str(tmp_path / "nothing"), "--out", str(new)]) == 1
        assert (old / table).is_file() and (new / table).is_file()


@pytest.mark.parametrize("name", NAMES)
def test_preset_choices_everywhere(name):
    for a in visible(subparsers()[name]):
        if a.dest == "preset":
            assert sorted(a.choices) == sorted(PRESETS), name
        if a.dest == "presets":
            assert a.type("fast,paper") == ["fast", "paper"]
            with pytest.raises(argparse.ArgumentTypeError, match="fastt"):
                a.type("fast,fastt")


def test_run_refuses_an_unknown_preset_before_any_step(monkeypatch, capsys):
    from pipeline.commands import run

    def no_step(*a, **k):
        raise AssertionError("a step ran")

    monkeypatch.setattr(run, "run_pipeline", no_step)
    monkeypatch.setattr(run, "run_capture", no_step)
    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--preset", "fastt"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'fastt'" in err and err.startswith("usage: nerflab run")


def test_every_command_that_trains_defaults_to_fast():
    from pipeline.commands.train import config_from_args

    parse = cli.build_parser().parse_args
    assert config_from_args(parse(["train", "d", "--out", "/nonexistent/r"])).preset == "fast"
    for argv in (["run"], ["capture-study"]):
        assert parse(argv).preset == "fast", argv
    assert parse(["batch"]).presets == ["fast"]


def test_run_passes_iters_minutes_and_seed_to_the_training(monkeypatch):
    from pipeline.commands import run

    calls = {}
    monkeypatch.setattr(run, "run_pipeline", lambda *a: calls.update(scene=a) or 0)
    monkeypatch.setattr(run, "run_capture", lambda *a: calls.update(capture=a) or 0)
    argv = ["run", "--iters", "5", "--minutes", "0.5", "--seed", "3", "--no-videos", "-q"]
    assert cli.main(argv) == 0
    scene = calls["scene"]
    assert scene[7] == 3  # synth's seed
    assert scene[8] == ("--iters", "5", "--minutes", "0.5", "--seed", "3")
    assert scene[9] == ("--no-videos",)
    assert cli.main(["run", "--images", "photos", "--seed", "4"]) == 0
    assert calls["capture"][6] == ("--seed", "4")  # a capture has no synth: the training's
    assert cli.main(["run"]) == 0 and calls["scene"][7] == 0 and calls["scene"][8] == ()


def test_ablation_has_a_default_output():
    assert cli.build_parser().parse_args(["ablation"]).out == "runs/ablation"


def test_render_writes_a_video_when_out_names_one(monkeypatch, tmp_path, capsys):
    from pipeline.commands import render

    seen = {}

    def fake_video(run_dir, out, settings, with_depth, data, progress, allow):
        seen.update(out=out, res=settings.max_side)
        return {"size": (8, 8), "frames": 1, "render_s_median": 0.0}

    monkeypatch.setattr(render, "render_video", fake_video)
    monkeypatch.setattr(render, "render_run", lambda *a, **k: pytest.fail("images rendered"))
    run_dir = str(tmp_path / "run")
    assert cli.main(["render", run_dir, "--out", str(tmp_path / "o.MP4"), "--res", "8"]) == 0
    assert seen == {"out": str(tmp_path / "o.MP4"), "res": 8}
    assert cli.main(["render", run_dir, "--video", str(tmp_path / "v.webm"), "-q"]) == 0
    assert seen["out"] == str(tmp_path / "v.webm")


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "{tmp}/nowhere", "--out", "{tmp}/run", "--iters", "1"],
        ["render", "{tmp}/nowhere", "--out", "{tmp}/images"],
        ["render", "{tmp}/nowhere", "--out", "{tmp}/orbit.mp4"],
    ],
    ids=["train", "render", "render-video"],
)
def test_input_is_checked_before_any_progress_bar(argv, tmp_path, capsys):
    assert cli.main([w.format(tmp=tmp_path) for w in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"nerflab {argv[0]}: error: ") and "nowhere" in err
    assert "|" not in err and "it/s" not in err, err  # no tqdm line before the error


@pytest.mark.parametrize(
    "name, setting",
    [
        ("auto", "auto"),
        ("PINHOLE", "pinhole"),
        ("pinhole", "pinhole"),
        ("SIMPLE_RADIAL", "simple_radial"),
        ("RADIAL", "radial"),
        ("radial", "radial"),
        ("OpenCV", "opencv"),
    ],
)
def test_camera_models_as_colmap_spells_them_in_either_case(name, setting):
    parse = cli.build_parser().parse_args
    assert parse(["pose", "d", "--out", "o", "--camera-model", name]).camera_model == setting


def test_an_unknown_camera_model_names_the_choices(capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["pose", "d", "--out", "o", "--camera-model", "fisheye"])
    err = capsys.readouterr().err
    assert "unknown camera model 'fisheye'" in err and "RADIAL" in err


def test_the_reference_writes_the_vocabulary_down():
    text = cli.reference_markdown()
    assert "## Vocabulary" in text
    for flag, _ in cli.VOCABULARY:
        assert f"| `{flag}` |" in text
    for command, old, new in cli.RENAMED:
        assert f"| {command} | `{old}` | `{new}` |" in text
