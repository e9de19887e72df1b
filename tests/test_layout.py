"""The house rules of DESIGN.md's layout, read off the source: the layers' import order, no import
circle between files or folders, no file over 400 lines, no function over 80."""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Lowest first. A module may import from its own layer or a lower one, never a higher one.
LAYERS = (
    ("fusion.data",),  # the data model
    ("fusion.estimate", "calibration"),  # the one estimate type; calibration maths on any Gaussian estimate
    ("fusion.casadi_calls", "fusion.dynamics", "fusion.torque", "fusion.grip_monitor"),  # what the estimators assume of
    # the object and grip, and the fast casadi evaluation the prior runs on
    ("fusion.state_space", "fusion.disagreement"),  # the one state-space model both fusions solve, and what
    # the sources' disagreement with its state adds to α's variance
    ("fusion.learned",),  # the network as a measurement
    ("fusion.noise", "fusion.ekf", "fusion.fused", "fusion.trial_problem", "fusion.linear_solve", "fusion.trial_factors",
     "fusion.smoother", "fusion.smoothed_output"),  # estimation
    ("fusion.control",),
    ("fusion.sim",),  # runs the controller (the closed loop, the Angle-Goal protocol)
    ("fusion.hw",),  # the rig, and hardware-in-the-loop over the simulator
    ("fusion.studies",),
    ("fusion.cli",),
)
MAX_FILE_LINES = 400
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted([*ROOT.glob("fusion/**/*.py"), *ROOT.glob("calibration/**/*.py")]):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The package modules ``name`` imports, at module level or inside functions."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, *([base] if base else [])])
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> int:
    if name == "fusion":  # the package's __init__: a docstring
        return 0
    for i, members in enumerate(LAYERS):
        if any(name == m or name.startswith(m + ".") for m in members):
            return i
    raise AssertionError(f"{name} is in no layer of tests/test_layout.py; place it (and say where in DESIGN.md)")


def _folder(name: str) -> str:
    """A module's folder; the package's own top-level modules are each their own node."""
    if MODULES[name].name == "__init__.py" or name.count(".") <= 1 and name.startswith("fusion."):
        return name
    return name.rpartition(".")[0]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one member (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_module_imports_only_from_its_layer_or_below():
    upward = [f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
              for a, targets in GRAPH.items() for b in sorted(targets) if _layer(b) > _layer(a)]
    assert not upward, "\n".join(upward)


def test_no_import_circle_between_files():
    assert not _cycles(GRAPH)


def test_no_import_circle_between_folders():
    folders = collections.defaultdict(set)
    for a, targets in GRAPH.items():
        folders[_folder(a)] |= {_folder(b) for b in targets} - {_folder(a)}
    assert not _cycles(dict(folders))


def test_the_rules_see_the_imports():
    """The checks above would pass on an empty graph: make sure they read the real one."""
    assert "fusion.data.trial" in GRAPH["fusion.data.trialfile"]
    assert "fusion.ekf" in GRAPH["fusion.fused"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_files_and_functions_stay_short(name):
    source = MODULES[name].read_text()
    assert len(source.splitlines()) <= MAX_FILE_LINES, f"{MODULES[name]} has {len(source.splitlines())} lines"
    long = [f"{node.name} ({node.end_lineno - node.lineno + 1} lines)" for node in ast.walk(ast.parse(source))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, f"{MODULES[name]}: {', '.join(long)}"
