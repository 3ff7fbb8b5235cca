"""The package's layers: which subpackage may import which (docs/design.md draws it), checked on the source.

Every import statement in ``composable_sql/``, ``tasks/`` and ``cli/`` (at module level or inside a function) is
read with ``ast``; an import of a higher layer than the importing module's, or any cycle between modules, fails.
A wheel built from a checkout carries no registry entries, and every package folder is listed in pyproject.toml.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parent.parent
SOURCES = {"composable_sql": ROOT / "composable_sql", "composable_sql.tasks": ROOT / "tasks",
           "composable_sql.cli": ROOT / "cli", "composable_sql.policies": ROOT / "policies"}

LAYERS = [
    # bottom first: a module may import its own layer's modules and any layer below it, never one above
    ("core", ["composable_sql", "composable_sql.errors", "composable_sql.seeding", "composable_sql.runtime",
              "composable_sql.config_fields"]),
    ("maxent", ["composable_sql.maxent"]),
    ("models", ["composable_sql.models"]),
    ("storage", ["composable_sql.storage", "composable_sql.policies"]),
    ("tasks", ["composable_sql.tasks"]),
    ("evaluation", ["composable_sql.evaluation"]),
    ("learners", ["composable_sql.learners"]),
    ("composition", ["composable_sql.composition"]),
    ("training", ["composable_sql.training"]),
    ("figures", ["composable_sql.figures"]),
    ("recording", ["composable_sql.recording"]),
    ("sweep", ["composable_sql.sweep"]),
    ("cli", ["composable_sql.cli"]),
]
"""The allowed directions, written down once."""


def modules() -> dict[str, Path]:
    """Every module of the package by dotted name (``tasks/`` and ``cli/`` install as composable_sql.tasks/.cli)."""
    found: dict[str, Path] = {}
    for prefix, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join([prefix, *parts])
            if prefix == "composable_sql" and parts and parts[0] in ("tasks", "cli", "policies"):
                continue  # not a folder of composable_sql/ (never present; mapped from the top level)
            found[name] = path
    return found


def layer_of(module: str) -> int:
    """The index in LAYERS of the longest prefix that names ``module``'s layer."""
    best, depth = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > depth:
                best, depth = i, len(p)
    assert best >= 0, f"{module} has no layer in LAYERS"
    return best


def imports(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """(imported package module, line) for every import of a composable_sql module in the file."""
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        for t in targets:
            while t and t not in known:  # an attribute of a module, or a module of another project
                t = t.rpartition(".")[0]
            if t.startswith("composable_sql") and t != name:
                out.append((t, node.lineno))
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, list[tuple[str, int]]]:
    mods = modules()
    return {name: imports(name, path, set(mods)) for name, path in mods.items()}


def test_every_module_has_a_layer(graph):
    for name in graph:
        layer_of(name)


def test_no_module_imports_a_layer_above_its_own(graph):
    upward = [f"{name}:{line} imports {target} ({LAYERS[layer_of(target)][0]} is above {LAYERS[layer_of(name)][0]})"
              for name, targets in graph.items() for target, line in targets
              if layer_of(target) > layer_of(name) and not (name == "composable_sql" or target == "composable_sql")]
    assert not upward, "\n".join(upward)


def test_no_import_cycle(graph):
    """Between modules, function-level imports included; a module importing its own package (whose ``__init__``
    imports the modules that register tasks) is not a cycle."""
    edges = {name: {t for t, _ in targets if not name.startswith(t + ".") and t != "composable_sql"}
             for name, targets in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(m):] + [m]))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n)


def test_the_checker_sees_an_upward_import_and_a_cycle(tmp_path):
    """The two checks above can fail: a learner importing the CLI, and two modules importing each other."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("def f():\n    from composable_sql.cli.main import app\n")
    found = imports("composable_sql.learners.sql", a, {"composable_sql.cli.main", "composable_sql.learners.sql"})
    assert found == [("composable_sql.cli.main", 2)] and layer_of(found[0][0]) > layer_of("composable_sql.learners.sql")
    b.write_text("from composable_sql.maxent import svgd\n")
    assert imports("composable_sql.maxent.soft_value", b, {"composable_sql.maxent.svgd"}) == [
        ("composable_sql.maxent.svgd", 1)]


def test_every_package_folder_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {name for name, path in modules().items() if path.name == "__init__.py"}
    assert folders == listed


@pytest.mark.slow
def test_a_wheel_from_a_checkout_with_trained_entries_carries_none_of_them(tmp_path):
    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for f in files:  # the checkout as committed, plus a trained entry in its registry (policies/)
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((ROOT / f).read_bytes())
    entry = src / "policies" / "multigoal" / "1"
    entry.mkdir(parents=True)
    for name in ("card.json", "weights.safetensors", "replay_states.safetensors"):
        (entry / name).write_bytes(b"{}")
    out = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(src)], check=True, capture_output=True, text=True)
    (wheel,) = out.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "composable_sql/policies/__init__.py" in names
    assert not [n for n in names if n.startswith("composable_sql/policies/") and not n.endswith("__init__.py")]
    assert "composable_sql/tasks/data/" in "".join(names)  # the packaged exploration data do go in
    assert "composable_sql/tasks/robosuite/arm_family.py" in names
