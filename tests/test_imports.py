"""Imports point down the layers and never form a loop (an AST walk over the package).

Layers, bottom to top: scene (and the helpers argtypes, jsonio) → geometry → modes →
data → model → sim → env → agents → train / CLI. A module may import its own layer or
one below; the package facade ``ctt_rl/__init__.py`` is above all of them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = {
    "ctt_rl": "ctt_rl",
    "envs": "ctt_rl.envs",
    "agents": "ctt_rl.agents",
    "train": "ctt_rl.train",
}
SIM = {
    "ctt_rl.envs.state",
    "ctt_rl.envs.sim",
    "ctt_rl.envs.lanes",
    "ctt_rl.envs.lane_kernels",
    "ctt_rl.envs.tracking",
    "ctt_rl.envs.idm",
}
LAYERS = ("scene", "geometry", "modes", "data", "model", "sim", "env", "agents", "train")
LAZY_SOURCES = {"ctt_rl.train.cli"}
"""Modules that may import inside functions: the CLI loads a subcommand's modules when
it runs (``ctt-rl --help`` stays fast)."""
LAZY_TARGETS = {"ctt_rl.envs.render", "ctt_rl.data.commonroad", "ctt_rl.envs.pz"}
"""Modules any module may import inside a function: each pulls a heavy optional library
in (matplotlib, commonroad-io, pettingzoo) that most callers never need."""


def layer(module: str) -> int:
    """The layer index of a ``ctt_rl`` module (``len(LAYERS)`` for the facade)."""
    parts = module.split(".")
    if module == "ctt_rl":
        return len(LAYERS)
    if module in SIM:
        return LAYERS.index("sim")
    sub = parts[1]
    name = {
        "scene": "scene",
        "argtypes": "scene",
        "jsonio": "scene",
        "geometry": "geometry",
        "polylines": "geometry",
        "modes": "modes",
        "language": "data",
        "language_parser": "data",
        "data": "data",
        "model": "model",
        "metrics": "model",
        "pretrained": "model",
        "envs": "env",
        "agents": "agents",
        "train": "train",
    }.get(sub)
    if name is None:
        raise AssertionError(f"{module}: no layer assigned (add it to tests/test_imports.py)")
    return LAYERS.index(name)


def modules() -> dict[str, Path]:
    """``{module name: file}`` of every module of the distribution."""
    out = {}
    for d, pkg in SOURCE_DIRS.items():
        for f in sorted((ROOT / d).rglob("*.py")):
            parts = [p for p in f.relative_to(ROOT / d).with_suffix("").parts if p != "__init__"]
            if d == "ctt_rl" and parts and parts[0] in SOURCE_DIRS:
                continue
            out[".".join([pkg, *parts])] = f
    return out


def imports(path: Path) -> list[tuple[str, int, bool]]:
    """``(imported ctt_rl module, line, inside a function)`` of one file."""
    tree = ast.parse(path.read_text())
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, nested: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = nested or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                if child.module.split(".")[0] == "ctt_rl":
                    found.append((child.module, child.lineno, nested))
            elif isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.split(".")[0] == "ctt_rl":
                        found.append((a.name, child.lineno, nested))
            visit(child, inner)

    visit(tree, False)
    return found


MODULES = modules()
GRAPH = {m: imports(f) for m, f in MODULES.items()}


def _resolve(target: str) -> str:
    """The module an import names (``from ctt_rl.envs.core import X``: ``ctt_rl.envs.core``)."""
    while target not in MODULES and "." in target:
        target = target.rsplit(".", 1)[0]
    return target


def test_every_module_has_a_layer() -> None:
    for m in MODULES:
        layer(m)


def test_imports_point_down() -> None:
    upward = []
    for m, found in GRAPH.items():
        for target, line, _ in found:
            t = _resolve(target)
            if t == "ctt_rl" or m == "ctt_rl":
                continue  # the facade (``ctt_rl.__file__``, ``__version__``)
            if layer(t) > layer(m):
                upward.append(f"{MODULES[m].relative_to(ROOT)}:{line} {m} -> {t}")
    assert not upward, "imports pointing up the layers:\n" + "\n".join(upward)


def test_no_imports_hidden_in_functions() -> None:
    hidden = [
        f"{MODULES[m].relative_to(ROOT)}:{line} imports {target}"
        for m, found in GRAPH.items()
        if m not in LAZY_SOURCES and m != "ctt_rl"
        for target, line, nested in found
        if nested and _resolve(target) not in LAZY_TARGETS
    ]
    assert not hidden, "ctt_rl imports inside functions:\n" + "\n".join(hidden)


def test_no_import_cycles() -> None:
    edges = {m: {_resolve(t) for t, _, _ in found} - {m, "ctt_rl"} for m, found in GRAPH.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def strongconnect(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            strongconnect(v)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize(
    ("module", "target", "ok"),
    [
        ("ctt_rl.envs.core", "ctt_rl.model.ctt", True),
        ("ctt_rl.model.ctt", "ctt_rl.envs.core", False),
        ("ctt_rl.envs.sim", "ctt_rl.envs.gym_env", False),
        ("ctt_rl.train.cli", "ctt_rl.agents.factory", True),
        ("ctt_rl.geometry", "ctt_rl.modes", False),
    ],
)
def test_layer_order_has_the_intended_direction(module: str, target: str, ok: bool) -> None:
    assert (layer(target) <= layer(module)) is ok
