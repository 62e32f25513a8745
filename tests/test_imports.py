"""The layout's import rules, read from the source (AST, every import a module makes, function-local ones
included): data flows one way, readers -> stage one -> cache -> stage two -> reports, with no circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "stipgraph"
LAYERS = (
    ("stipgraph.version", "stipgraph.errors", "stipgraph.io"),
    ("stipgraph.protocols", "stipgraph.location_protocol"),
    ("stipgraph.datasets", "stipgraph.cache", "stipgraph.data", "stipgraph.data_manifest"),
    ("stipgraph.extract", "stipgraph.graphmodel"),
    ("stipgraph.sample_data", "stipgraph.demo", "stipgraph.online", "stipgraph.export", "stipgraph.render"),
    ("stipgraph.cli", "stipgraph.commands", "stipgraph.__main__", "stipgraph"),
)
"""Lowest first; a module may import modules of its own layer or below, never above."""
FORBIDDEN = {
    "stipgraph.extract": ("stipgraph.graphmodel",),
    "stipgraph.graphmodel": ("stipgraph.extract", "stipgraph.datasets"),
}
"""Package -> packages it must never import, even where the layers would allow it."""
CACHE_MAY_IMPORT = ("stipgraph.cache", "stipgraph.errors", "stipgraph.io", "stipgraph.protocols", "stipgraph.version")
STAGE_TWO_ROOMS = ("scoring", "settings", "models", "tasks", "training", "evaluation", "experiments")
"""Stage two's rooms (`stipgraph.graphmodel.<room>`), lowest first: a room imports its own and lower rooms only."""
CLI_ENTRY = "stipgraph.__main__"
"""`python -m stipgraph`: the command line's own entry point, the one module that imports `cli`."""


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(path): path for path in PACKAGE.rglob("*.py")}


def imports_of(path: Path, known: set[str]) -> set[str]:
    """Every stipgraph module (or package) `path` imports; `from p import m` names the submodule p.m."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the module's own package
                package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known)
    return {name for name in found if name == "stipgraph" or name.startswith(("stipgraph.", "support", "tests"))}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    found = modules()
    known = set(found)
    return {name: imports_of(path, known) for name, path in found.items()}


def layer_of(module: str) -> int:
    best = None
    for index, members in enumerate(LAYERS):
        for member in members:
            if (module == member or module.startswith(member + ".")) and member != "stipgraph":
                if best is None or len(member) > best[1]:
                    best = (index, len(member))
    if best is None and module == "stipgraph":
        return len(LAYERS) - 1
    assert best is not None, f"{module} is in no layer of LAYERS; add it"
    return best[0]


def room_of(module: str) -> int:
    """The rank of a stage-two module's room in `STAGE_TWO_ROOMS`; an AssertionError for a module in none."""
    parts = module.split(".")
    assert len(parts) > 3 and parts[:2] == ["stipgraph", "graphmodel"] and parts[2] in STAGE_TWO_ROOMS, (
        f"{module} is in no room of STAGE_TWO_ROOMS; put it in one")
    return STAGE_TWO_ROOMS.index(parts[2])


def within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_every_module_has_a_layer(graph):
    for module in graph:
        layer_of(module)


def test_no_import_goes_up_a_layer(graph):
    wrong = [f"{module} -> {target}" for module, targets in graph.items() for target in targets
             if target.startswith("stipgraph") and layer_of(target) > layer_of(module)]
    assert not wrong, wrong


def test_stage_two_is_in_rooms_and_no_room_imports_a_higher_one(graph):
    stage_two = [module for module in graph if within(module, "stipgraph.graphmodel")
                 and module not in ("stipgraph.graphmodel", *(f"stipgraph.graphmodel.{room}" for room in STAGE_TWO_ROOMS))]
    assert stage_two
    wrong = [f"{module} -> {target}" for module in stage_two for target in graph[module]
             if target in stage_two and room_of(target) > room_of(module)]
    assert not wrong, wrong


def test_stages_and_the_cache_keep_to_their_side(graph):
    wrong = []
    for module, targets in graph.items():
        for package, banned in FORBIDDEN.items():
            if within(module, package):
                wrong += [f"{module} -> {t}" for t in targets if any(within(t, b) for b in banned)]
        if within(module, "stipgraph.cache"):
            wrong += [f"{module} -> {t}" for t in targets
                      if t != "stipgraph" and not any(within(t, allowed) for allowed in CACHE_MAY_IMPORT)]
    assert not wrong, wrong


def test_nothing_imports_the_cli_or_the_test_support(graph):
    wrong = [f"{module} -> {t}" for module, targets in graph.items() for t in targets
             if (within(t, "stipgraph.cli") and module != CLI_ENTRY) or t.startswith(("support", "tests"))]
    assert not wrong, wrong


def test_no_import_circles(graph):
    """Depth-first search over every import, function-local ones included: a circle would need a lazy import."""
    edges = {module: {t for t in targets if t in graph and t != module} for module, targets in graph.items()}
    state: dict[str, int] = {}
    circles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(edges[module]):
            if state.get(target) == 1:
                circles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [module])
    assert not circles, circles


def test_the_rules_catch_what_they_forbid(tmp_path):
    """The checks above see through `from package import module` and function-local imports."""
    source = tmp_path / "stipgraph" / "extract" / "bad.py"
    source.parent.mkdir(parents=True)
    source.write_text("def f():\n    from stipgraph.graphmodel.training import train\n    import support.mutate\n")
    found = imports_of(source, {"stipgraph.graphmodel.training.train"})
    assert {"stipgraph.graphmodel.training", "stipgraph.graphmodel.training.train", "support.mutate"} <= found
    assert room_of("stipgraph.graphmodel.training.train") > room_of("stipgraph.graphmodel.settings.options")
