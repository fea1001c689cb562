"""The house rules a newcomer relies on to find the room for a change from the tree alone."""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

from tests.test_layers import PACKAGES, ROOT, module_name

MAX_MODULES_PER_FOLDER = 15
MAX_MODULE_DOCSTRING_LINES = 25
SHARED_STEMS = {"__init__", "__main__", "config"}  # a stage's own config.py may share its stem


def modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_no_two_modules_share_a_stem():
    stems = Counter(p.stem for p in modules() if p.stem not in SHARED_STEMS)
    shared = {
        s: [str(p.relative_to(ROOT)) for p in modules() if p.stem == s]
        for s, n in stems.items()
        if n > 1
    }
    assert not shared, shared


def test_no_folder_holds_more_than_15_modules():
    counts = Counter(p.parent for p in modules() if p.stem != "__init__")
    crowded = {str(d.relative_to(ROOT)): n for d, n in counts.items() if n > MAX_MODULES_PER_FOLDER}
    assert not crowded, crowded


def test_module_docstrings_are_short_contracts():
    long = {}
    for p in modules():
        doc = ast.get_docstring(ast.parse(p.read_text()), clean=False) or ""
        if len(doc.splitlines()) > MAX_MODULE_DOCSTRING_LINES:
            long[str(p.relative_to(ROOT))] = len(doc.splitlines())
    assert not long, f"module docstrings over {MAX_MODULE_DOCSTRING_LINES} lines: {long}"


def test_only_the_commands_package_parses_arguments():
    found = []
    for p in modules():
        mod = module_name(p, ROOT)
        if mod.startswith("pipeline.commands"):
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            if "argparse" in names:
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}")
    assert not found, "argparse outside pipeline/commands: " + ", ".join(found)


def test_every_subcommand_is_a_module_with_add_arguments_and_run():
    from pipeline.commands.main import COMMANDS

    for name, module, help_text in COMMANDS:
        assert callable(module.add_arguments) and callable(module.run), name
        assert module.__doc__ and help_text, name


MODEL_TYPES = {"FastModel", "NerfModel", "HashGridFieldConfig", "MlpFieldConfig"}
KIND_OWNERS = {"nerf/models/registry.py", "nerf/config.py", "nerf/fields/mlp.py"}


def kind_tests(source: str) -> list[int]:
    """Lines that tell model or field kinds apart: isinstance against a model or field-config type,
    ``hasattr`` on a model, or a comparison with a ``.kind``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            if node.func.id == "isinstance" and len(node.args) == 2:
                names = {
                    n.attr if isinstance(n, ast.Attribute) else getattr(n, "id", "")
                    for n in ast.walk(node.args[1])
                }
                if names & MODEL_TYPES:
                    out.append(node.lineno)
            if node.func.id == "hasattr" and "model" in ast.unparse(node.args[0]):
                out.append(node.lineno)
        if isinstance(node, ast.Compare) and any(
            isinstance(x, ast.Attribute) and x.attr == "kind"
            for x in [node.left, *node.comparators]
        ):
            out.append(node.lineno)
    return out


def test_only_the_registry_tells_model_kinds_apart():
    found = [
        f"{p.relative_to(ROOT)}:{ln}"
        for p in modules()
        if p.parts[len(ROOT.parts)] == "nerf" and str(p.relative_to(ROOT)) not in KIND_OWNERS
        for ln in kind_tests(p.read_text())
    ]
    assert not found, "kind tests outside nerf/models/registry.py: " + ", ".join(found)


def test_the_kind_scan_sees_each_form():
    assert kind_tests("isinstance(cfg.field, C.HashGridFieldConfig)\n") == [1]
    assert kind_tests("hasattr(run.model, 'grid')\n") == [1]
    assert kind_tests("x = cfg.field.kind == 'hashgrid'\n") == [1]
    assert kind_tests("isinstance(x, dict)\n") == []
