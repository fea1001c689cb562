"""Every ``nerflab ...`` and ``make ...`` line of README.md and docs/*.md is accepted as written.

The lines are taken from fenced code blocks and from inline code. A ``nerflab`` line is parsed by
the real argument parser (``pipeline.commands.main.build_parser``), nothing runs; a ``make`` line
is dry-run (``make -n``) in the checkout and each ``nerflab`` command make would run is parsed too.
The docs' own notation is read as a reader reads it: ``[optional parts]`` are given, the first of
``a|b`` alternatives is taken, ``...`` is dropped, and an upper-case placeholder (``N``, ``RES``,
``PRESET``) is given a sample value where the option needs a typed one (paths such as ``DIR`` stay
as written). Inline code that quotes part of a command (``nerflab export --mesh``) must name a
subcommand and options that exist; a line whose subcommand is itself a placeholder
(``nerflab <subcommand>``, ``nerflab COMMAND: error``) is a template and is left out.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import NamedTuple

import pytest

from pipeline.commands.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# sample values for the placeholders the docs write where an option takes a number or a choice
PLACEHOLDERS = {
    "N": "4",
    "M": "1",
    "CELLS": "1",
    "VALUE": "0.5",
    "RES": "256",
    "VIEWS": "40",
    "SPP": "64",
    "SEED": "0",
    "FRAMES": "48",
    "ITERS": "10",
    "MINUTES": "1",
    "DOWNSCALE": "1",
    "PRESET": "fast",
    "POSES": "colmap",
    "MAPPER": "global",
    "PORT": "8080",
    "RESOLUTION": "256",
    "SCENE": "default",
    "WORKERS": "1",
    "X0,Y0,Z0,X1,Y1,Z1": "0,0,0,1,1,1",
}
COMMAND = re.compile(r"^(?:[A-Z_]+=\S+\s+)*(nerflab|make)(\s|$)")
INLINE = re.compile(r"`((?:nerflab|make) [^`]+)`")


class DocLine(NamedTuple):
    """One command line of the docs, where it was found."""

    where: str  # FILE:LINE
    text: str  # the command as written (comments and prompts dropped, continuations joined)
    inline: bool  # from inline code (may quote part of a command) rather than a code block


def strip_comment(line: str) -> str:
    """``line`` without a trailing ``# comment`` (a ``#`` after white space, outside quotes)."""
    try:
        words = shlex.split(line, comments=False, posix=True)
    except ValueError:
        words = None
    if words is not None and "#" not in " ".join(words):
        return line
    return re.split(r"\s+#(?:\s|$)", line, maxsplit=1)[0]


def block_commands(lines: list[str]) -> list[tuple[int, str]]:
    """(line number, command) of every ``nerflab``/``make`` command in fenced code blocks,
    backslash continuations joined and ``&&`` chains split."""
    found, inside, i = [], False, 0
    while i < len(lines):
        start, text = i + 1, lines[i].strip()
        i += 1
        if text.startswith("```"):
            inside = not inside
            continue
        if not inside:
            continue
        while text.endswith("\\") and i < len(lines):
            text, i = text[:-1] + " " + lines[i].strip(), i + 1
        text = strip_comment(text.removeprefix("$ ")).strip()
        found += [(start, part.strip()) for part in text.split("&&") if COMMAND.match(part.strip())]
    return found


def inline_commands(lines: list[str]) -> list[tuple[int, str]]:
    """(line number, command) of every inline-code ``nerflab ...``/``make ...`` outside blocks."""
    found, inside = [], False
    for n, line in enumerate(lines, 1):
        if line.strip().startswith("```"):
            inside = not inside
            continue
        if not inside:
            for text in INLINE.findall(line):
                found += [(n, part.strip()) for part in text.split("&&")]
    return found


def doc_lines(kind: str) -> list[DocLine]:
    """Every ``kind`` ("nerflab" or "make") command line of README.md and docs/*.md."""
    out = []
    for path in DOCS:
        lines = path.read_text().splitlines()
        name = path.relative_to(ROOT)
        for inline, found in ((False, block_commands(lines)), (True, inline_commands(lines))):
            for n, text in found:
                m = COMMAND.match(text)
                if m and m.group(1) == kind:
                    out.append(DocLine(f"{name}:{n}", text, inline))
    return out


def first_alternative(group: str) -> str:
    """An optional ``[...]`` group as given: its first `` | `` alternative."""
    return group.split(" | ")[0]


def as_words(text: str) -> list[str]:
    """The words of a documented command line, its notation resolved (module docstring)."""
    while True:
        resolved = re.sub(r"\[([^\[\]]*)\]", lambda m: first_alternative(m.group(1)), text)
        if resolved == text:
            break
        text = resolved
    words = []
    for word in shlex.split(text):
        if word in ("...", "…"):
            continue
        if "|" in word and not word.startswith("-"):
            word = word.split("|")[0]
        if "=" in word and not word.startswith("-"):
            name, value = word.split("=", 1)
            word = f"{name}={PLACEHOLDERS.get(value, value)}"
        words.append(PLACEHOLDERS.get(word, word))
    while words and re.fullmatch(r"[A-Z_]+=.*", words[0]):
        words.pop(0)  # the environment of the command (RAY_AUTH_MODE=token nerflab ...)
    return words


def is_template(words: list[str]) -> bool:
    """A line whose subcommand is a placeholder: the shape of every command, not one command."""
    return len(words) > 1 and not re.fullmatch(r"-{0,2}[a-z][a-z0-9-]*", words[1])


def parse(argv: list[str]) -> tuple[int, str]:
    """``nerflab argv`` through the real parser: (exit status, what it printed); 0 when it parsed
    (``--help`` and ``--version`` exit 0 too)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:
            return int(e.code or 0), err.getvalue()
    return 0, ""


def subcommand_options(name: str) -> set[str]:
    """Every option string of subcommand ``name`` and of the top-level parser."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    options = {s for a in parser._actions for s in a.option_strings}
    return options | {s for a in sub.choices[name]._actions for s in a.option_strings}


def check_nerflab(line: DocLine) -> None:
    words = as_words(line.text)
    argv = words[1:]
    if len(argv) == 0 or is_template(words):
        return
    rc, err = parse(argv)
    if rc == 0:
        return
    partial = "required" in err or "expected one argument" in err
    assert line.inline and partial, f"{line.where}: `{line.text}` is refused: {err.strip()}"
    # a quoted part of a command: the subcommand and each of its options exist
    rc, err = parse([argv[0], "--help"])
    assert rc == 0, f"{line.where}: `{line.text}`: no subcommand {argv[0]!r}: {err.strip()}"
    known = subcommand_options(argv[0])
    unknown = [w for w in argv[1:] if w.startswith("-") and w.split("=")[0] not in known]
    assert not unknown, f"{line.where}: `{line.text}`: {argv[0]} has no option {unknown}"


NERFLAB_LINES = doc_lines("nerflab")
MAKE_LINES = doc_lines("make")


def test_the_docs_hold_commands_of_both_kinds():
    assert len(NERFLAB_LINES) > 50 and len(MAKE_LINES) > 30
    where = {line.where.split(":")[0] for line in NERFLAB_LINES + MAKE_LINES}
    assert "README.md" in where and "docs/make.md" in where


@pytest.mark.parametrize("line", NERFLAB_LINES, ids=lambda line: line.where)
def test_every_documented_nerflab_line_parses(line):
    check_nerflab(line)


def make_env() -> dict[str, str]:
    """This environment without make's own variables and without any the Makefile reads, so that
    a dry run sees the Makefile's defaults."""
    names = set(re.findall(r"^([A-Z_]+) *\??=", (ROOT / "Makefile").read_text(), re.M))
    drop = names | {"MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "GNUMAKEFLAGS"}
    return {k: v for k, v in os.environ.items() if k not in drop}


def dry_run(words: list[str]) -> subprocess.CompletedProcess:
    """``make -n words`` in the checkout (nothing runs; recursive makes are dry too)."""
    return subprocess.run(
        ["make", "-n", "--no-print-directory", *words],
        cwd=ROOT,
        env=make_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


def nerflab_commands(dry_output: str) -> list[str]:
    """The ``nerflab`` command lines a dry run printed, continuations joined."""
    joined = re.sub(r"\\\n", " ", dry_output)
    return [m.group(1) for m in re.finditer(r"^\S*nerflab (.*)$", joined, re.M)]


NEEDS_MAKE = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


@NEEDS_MAKE
@pytest.mark.parametrize("line", MAKE_LINES, ids=lambda line: line.where)
def test_every_documented_make_line_dry_runs_into_commands_that_parse(line):
    words = as_words(line.text)[1:]
    if not words:
        return
    done = dry_run(words)
    assert done.returncode == 0, f"{line.where}: `{line.text}`: {done.stderr.strip()}"
    for command in nerflab_commands(done.stdout):
        argv = as_words(command)
        rc, err = parse(argv)
        assert rc == 0, f"{line.where}: `{line.text}` runs `nerflab {command}`: {err.strip()}"


def test_the_notation_of_the_docs_resolves_as_a_reader_reads_it():
    assert as_words("nerflab render RUN --path orbit|spiral [--max-side N] ...") == [
        *("nerflab", "render", "RUN", "--path", "orbit", "--max-side", "4"),
    ]
    assert as_words("nerflab render R [--split test | --path spiral]") == [
        *("nerflab", "render", "R", "--split", "test"),
    ]
    assert as_words("make export [RESOLUTION=256] PRESET=PRESET") == [
        *("make", "export", "RESOLUTION=256", "PRESET=fast"),
    ]
    assert is_template(["nerflab", "<subcommand>", "--help"])
    assert is_template(["nerflab", "COMMAND:", "error:"])
    assert not is_template(["nerflab", "--version"])


@NEEDS_MAKE
def test_a_wrong_line_is_caught():
    """The checks refuse what a reader could not run: an unknown flag, a bad value, a missing
    target."""
    with pytest.raises(AssertionError, match="refused"):
        check_nerflab(DocLine("x:1", "nerflab train DATA --out RUN --no-such-flag", False))
    with pytest.raises(AssertionError, match="refused"):
        check_nerflab(DocLine("x:1", "nerflab synth --scene default --out D --res many", False))
    with pytest.raises(AssertionError, match="has no option"):
        check_nerflab(DocLine("x:1", "nerflab export --no-such-flag --mesh", True))
    assert dry_run(["no-such-target"]).returncode != 0
