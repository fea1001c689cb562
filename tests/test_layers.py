"""The import rule: first-party imports go down the layers only, sit at the top of modules, and
form no cycle.

Layers, lowest first (a module may import its own group and any lower level, except a sibling
stage)::

    0  core           pipeline.core        conventions, cameras, Sim(3), image I/O, files, metrics,
                                           errors
    1  stages         synth | pose | nerf  stage libraries; never import each other. Inside nerf:
                        nerf (config, types) < kernels < components < fields < models < data
                        < engine (step, optim, budget, run dir) < adaptive (rules, probe, refit)
                        < nerf.trainer (the loop) < nerf.inference (open_run) < export
    10 eval, viewer   pipeline.eval | pipeline.viewer     scoring, reports, videos; the live viewer
    11 orchestrate    pipeline.orchestrate                the pipeline's steps, batches, jobs (Ray)
    12 benchmarks     pipeline.benchmarks                 regression suite, step speed, roofline
    13 studies        pipeline.studies                    ablation, tradeoff, capture artefacts
    14 commands       pipeline.commands                   all argument parsing: one module per
                                                        subcommand
    15 entry points   any ``__main__`` module             ``python -m synth``,
                                                        ``python -m pipeline.commands``

The checker parses the source (no imports are executed), so it also sees imports inside functions
and imports under ``if TYPE_CHECKING:``.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("synth", "nerf", "pipeline")
# (module prefix, level, group, stage): the longest matching prefix wins; modules of different
# stages never import each other, whatever their levels.
GROUPS = (
    ("pipeline.core", 0, "core", None),
    ("synth", 1, "synth", "synth"),
    ("pipeline.pose", 1, "pose", "pose"),
    ("nerf", 1, "nerf", "nerf"),
    ("nerf.kernels", 2, "nerf.kernels", "nerf"),
    ("nerf.components", 3, "nerf.components", "nerf"),
    ("nerf.fields", 4, "nerf.fields", "nerf"),
    ("nerf.models", 5, "nerf.models", "nerf"),
    ("nerf.data", 6, "nerf.data", "nerf"),
    ("nerf.engine", 7, "nerf.engine", "nerf"),
    ("nerf.adaptive", 8, "nerf.adaptive", "nerf"),
    ("nerf.trainer", 8.5, "nerf.trainer", "nerf"),
    ("nerf.inference", 8.7, "nerf.inference", "nerf"),
    ("nerf.export", 9, "nerf.export", "nerf"),
    ("pipeline", 10, "orchestration", None),
    ("pipeline.eval", 10, "eval", None),
    ("pipeline.viewer", 10, "viewer", None),
    ("pipeline.orchestrate", 11, "orchestrate", None),
    ("pipeline.benchmarks", 12, "benchmarks", None),
    ("pipeline.studies", 13, "studies", None),
    ("pipeline.commands", 14, "commands", None),
)
ENTRY_POINT = (15, "entry point", None)


class Violation(NamedTuple):
    module: str
    line: int
    imported: str
    why: str

    def __str__(self) -> str:
        return f"{self.module}:{self.line} imports {self.imported}: {self.why}"


def classify(module: str) -> tuple[float, str, str | None]:
    """``(level, group, stage)`` of a module."""
    if module.split(".")[-1] == "__main__":
        return ENTRY_POINT
    best = max(
        (g for g in GROUPS if module == g[0] or module.startswith(g[0] + ".")),
        key=lambda g: len(g[0]),
    )
    return best[1], best[2], best[3]


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """First-party module names an import statement refers to (relative imports resolved)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
            # `from . import x`: x may be a submodule
            names = [f"{prefix}.{a.name}" for a in node.names] if not node.module else [prefix]
        else:
            names = [node.module] if node.module else []
            if node.module in PACKAGES:
                names = [f"{node.module}.{a.name}" for a in node.names]
    return [n for n in names if n.split(".")[0] in PACKAGES]


def check_source(source: str, module: str, is_package: bool = False) -> list[Violation]:
    tree = ast.parse(source)
    top_level = {id(n) for n in tree.body}
    # imports under a module-level `if`/`try` (version switches) count as top level
    for n in tree.body:
        if isinstance(n, (ast.If, ast.Try)):
            top_level |= {id(m) for m in ast.walk(n)}
    rank, group, stage = classify(module)
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        for target in imported_modules(node, module, is_package):
            t_rank, t_group, t_stage = classify(target)
            if id(node) not in top_level:
                out.append(
                    Violation(module, node.lineno, target, "first-party import inside a function")
                )
            if t_group == group:
                continue
            if stage and t_stage and stage != t_stage:
                out.append(
                    Violation(
                        module,
                        node.lineno,
                        target,
                        f"{group} may not import a sibling stage ({t_group})",
                    )
                )
            elif t_rank >= rank:
                kind = "a sibling group" if t_rank == rank else "a higher layer"
                out.append(
                    Violation(
                        module, node.lineno, target, f"{group} may not import {kind} ({t_group})"
                    )
                )
    return out


def project_violations(root: Path = ROOT) -> list[Violation]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out += check_source(
                path.read_text(), module_name(path, root), path.name == "__init__.py"
            )
    return out


def test_project_imports_go_down_the_layers():
    violations = project_violations()
    assert not violations, "\n".join(map(str, violations))


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the first-party modules it imports
    (``from pkg import mod`` resolved to the module)."""
    modules = {module_name(p, root): p for pkg in PACKAGES for p in (root / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target in imported_modules(node, mod, path.name == "__init__.py"):
                subs = (
                    [f"{target}.{a.name}" for a in node.names]
                    if isinstance(node, ast.ImportFrom)
                    else []
                )
                found = [t for t in subs if t in modules] or [target]
                for t in found:
                    while t not in modules and "." in t:
                        t = t.rsplit(".", 1)[0]  # `from pkg.mod import name` -> pkg.mod
                    if t in modules and t != mod:
                        graph[mod].add(t)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    cycles = import_cycles(import_graph())
    assert not cycles, "import cycles (type-only imports count):\n" + "\n".join(
        " <-> ".join(c) for c in cycles
    )


def test_cycle_finder_finds_a_cycle_and_passes_a_chain():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": {"c"}}) == []


@pytest.mark.parametrize(
    "module, source, why",
    [
        (
            "pipeline.core.conventions",
            "from nerf.data.loader import load_dataset\n",
            "higher layer",
        ),
        ("pipeline.core.fsutil", "from pipeline.orchestrate import runner\n", "higher layer"),
        ("synth.dataset", "import nerf.config\n", "sibling stage"),
        ("nerf.data.loader", "from synth import scene\n", "sibling stage"),
        ("nerf.components.volume", "from pipeline.pose.stage import run_pose\n", "sibling stage"),
        ("pipeline.pose.stage", "from ..eval import run_eval\n", "higher layer"),
        ("nerf.trainer", "def f():\n    from . import rundir\n", "inside a function"),
        ("nerf.components.volume", "from nerf.models.fast import FastModel\n", "higher layer"),
        ("nerf.trainer", "from nerf.export.images import render_run\n", "higher layer"),
        (
            "pipeline.eval.score",
            "from pipeline.viewer.server import FieldViewer\n",
            "sibling group",
        ),
        (
            "pipeline.studies.ablation_study",
            "from pipeline.commands.args import positive_int\n",
            "higher layer",
        ),
    ],
)
def test_checker_catches_a_deliberate_violation(module, source, why):
    found = check_source(source, module)
    assert found and any(why in v.why for v in found), found


@pytest.mark.parametrize(
    "module, source",
    [
        (
            "nerf.trainer",
            "from . import rundir\nfrom nerf.models import fast\n"
            "from pipeline.core.fsutil import x\n",
        ),
        (
            "pipeline.eval.evaluation",
            "from nerf.trainer import train\nfrom synth import scene\n"
            "from pipeline.pose.stage import run_pose\n",
        ),
        ("pipeline.commands.pose", "from pipeline.pose.stage import run_pose\n"),
        ("synth.__main__", "from pipeline.commands.main import main\n"),
        (
            "synth.scene",
            "import sys\nif sys.version_info < (3, 11):\n    import tomli as tomllib\n",
        ),
    ],
)
def test_checker_allows_downward_and_same_group_imports(module, source):
    assert check_source(source, module) == []


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


def is_cli_module(module: str) -> bool:
    """Only the commands package (and entry points) know the command line."""
    return module.startswith("pipeline.commands") or module.endswith("__main__")


def flags_in_raises(source: str) -> list[tuple[int, str]]:
    """``(line, text)`` of every raised message that quotes a command-line flag."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Raise) and node.exc is not None:
            for sub in ast.walk(node.exc):
                if (
                    isinstance(sub, ast.Constant)
                    and isinstance(sub.value, str)
                    and FLAG.search(sub.value)
                ):
                    out.append((node.lineno, sub.value))
    return out


def test_library_errors_quote_no_command_line_flags():
    """The library does not know which CLI called it: only the CLIs name flags."""
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if not is_cli_module(module_name(path, ROOT)):
                found += [
                    f"{path.relative_to(ROOT)}:{ln}: {text!r}"
                    for ln, text in flags_in_raises(path.read_text())
                ]
    assert not found, "\n".join(found)


def test_flag_scan_finds_a_quoted_flag():
    assert flags_in_raises('raise ValueError(f"{x}: use --resume to continue")\n')
    assert not flags_in_raises('raise ValueError("a well-known bad value -- see the docs")\n')
