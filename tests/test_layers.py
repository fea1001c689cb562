"""The import rule: first-party imports go down the layers only, and sit at the top of modules.

Layers, lowest first (a module may import its own group and any lower layer, nothing else)::

    core           pipeline.core                      conventions, cameras, Sim(3), image I/O, files, metrics, errors
    stages         synth | nerf | pipeline.pose       stage libraries and their thin CLIs; never import each other
    orchestration  pipeline (everything else)         eval, reports, run, studies, benchmarks, the nerflab CLI

The checker parses the source (no imports are executed), so it also sees imports inside functions.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("synth", "nerf", "pipeline")
# (module prefix, layer rank, group): the longest matching prefix wins.
GROUPS = (
    ("pipeline.core", 0, "core"),
    ("synth", 1, "synth"),
    ("nerf", 1, "nerf"),
    ("pipeline.pose", 1, "pose"),
    ("pipeline", 2, "orchestration"),
)


class Violation(NamedTuple):
    module: str
    line: int
    imported: str
    why: str

    def __str__(self) -> str:
        return f"{self.module}:{self.line} imports {self.imported}: {self.why}"


def classify(module: str) -> tuple[int, str]:
    best = max((g for g in GROUPS if module == g[0] or module.startswith(g[0] + ".")), key=lambda g: len(g[0]))
    return best[1], best[2]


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
    rank, group = classify(module)
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        for target in imported_modules(node, module, is_package):
            t_rank, t_group = classify(target)
            if id(node) not in top_level:
                out.append(Violation(module, node.lineno, target, "first-party import inside a function"))
            if t_group == group:
                continue
            if t_rank >= rank:
                kind = "a sibling stage" if t_rank == rank else "a higher layer"
                out.append(Violation(module, node.lineno, target, f"{group} may not import {kind} ({t_group})"))
    return out


def project_violations(root: Path = ROOT) -> list[Violation]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out += check_source(path.read_text(), module_name(path, root), path.name == "__init__.py")
    return out


def test_project_imports_go_down_the_layers():
    violations = project_violations()
    assert not violations, "\n".join(map(str, violations))


@pytest.mark.parametrize("module, source, why", [
    ("pipeline.core.conventions", "from nerf.data import load_dataset\n", "higher layer"),
    ("pipeline.core.fsutil", "from pipeline import run\n", "higher layer"),
    ("synth.dataset", "import nerf.config\n", "sibling stage"),
    ("nerf.data", "from synth import scene\n", "sibling stage"),
    ("pipeline.pose.stage", "from ..eval import run_eval\n", "higher layer"),
    ("nerf.trainer", "def f():\n    from . import fast\n", "inside a function"),
])
def test_checker_catches_a_deliberate_violation(module, source, why):
    found = check_source(source, module)
    assert found and any(why in v.why for v in found), found


@pytest.mark.parametrize("module, source", [
    ("nerf.trainer", "from . import fast\nfrom pipeline.core.fsutil import fingerprint\nimport torch\n"),
    ("pipeline.eval", "from nerf.trainer import load_run\nfrom synth import scene\nfrom .pose import run_pose\n"),
    ("pipeline.pose.cli", "from .stage import run_pose\n"),
    ("synth.scene", "import sys\nif sys.version_info < (3, 11):\n    import tomli as tomllib\n"),
])
def test_checker_allows_downward_and_same_group_imports(module, source):
    assert check_source(source, module) == []


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")
CLI_MODULES = {"pipeline.cli", "pipeline.run", "pipeline.bench", "nerf.bench", "nerf.cli", "synth.cli", "synth.__main__",
               "pipeline.eval_cli", "pipeline.pose.cli", "pipeline.studies.ablation", "pipeline.studies.tradeoff"}


def flags_in_raises(source: str) -> list[tuple[int, str]]:
    """``(line, text)`` of every raised message that quotes a command-line flag."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Raise) and node.exc is not None:
            for sub in ast.walk(node.exc):
                if isinstance(sub, ast.Constant) and isinstance(sub.value, str) and FLAG.search(sub.value):
                    out.append((node.lineno, sub.value))
    return out


def test_library_errors_quote_no_command_line_flags():
    """The library does not know which CLI called it: only the CLIs name flags."""
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if module_name(path, ROOT) not in CLI_MODULES:
                found += [f"{path.relative_to(ROOT)}:{ln}: {text!r}" for ln, text in flags_in_raises(path.read_text())]
    assert not found, "\n".join(found)


def test_flag_scan_finds_a_quoted_flag():
    assert flags_in_raises('raise ValueError(f"{x}: use --resume to continue")\n')
    assert not flags_in_raises('raise ValueError("a well-known bad value -- see the docs")\n')
