"""The package's shape: imports point down the declared layers only, no import circles, and no
module over 500 lines. The layer map lives here (docs/ARCHITECTURE.md shows the same picture).

Every import counts, also the ones inside functions: a lazy import that points up is still a
circle waiting to happen.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sfs_jax"
MAX_LINES = 500

# Bottom to top. A module may import modules of its own layer or of layers below; in layers
# marked separate, packages may not import each other (siblings stay independent).
LAYERS: list[tuple[str, tuple[str, ...], bool]] = [
    ("library", ("sfs_jax", "sfs_jax.classes", "sfs_jax.config", "sfs_jax.files",
                 "sfs_jax.losses", "sfs_jax.optim", "sfs_jax.metrics", "sfs_jax.step",
                 "sfs_jax.parallel", "sfs_jax.checkpoint", "sfs_jax.seeds", "sfs_jax.viz",
                 "sfs_jax.timing", "sfs_jax.evaluation", "sfs_jax.workdir_config",
                 "sfs_jax.workdir_lock",
                 "sfs_jax.models", "sfs_jax.data"), False),
    ("run", ("sfs_jax.run",), False),
    ("cli", ("sfs_jax.cli",), False),
    ("tools", ("sfs_jax.training", "sfs_jax.deploy", "sfs_jax.benchmarks"), True),
    ("studies", ("sfs_jax.studies",), False),
    ("commands", ("sfs_jax.train", "sfs_jax.evaluate", "sfs_jax.predict", "sfs_jax.export",
                  "sfs_jax.sweep", "sfs_jax.aggregate", "sfs_jax.benchmark",
                  "sfs_jax.data.__main__", "sfs_jax.models.__main__"), False),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def owner(module: str) -> tuple[int, str]:
    """(layer index, the layer prefix that holds ``module``): the longest matching prefix."""
    best = None
    for index, (_, prefixes, _) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (
                    best is None or len(prefix) > len(best[1])):
                best = (index, prefix)
    if best is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS")
    return best


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``module`` imports (``from a import b`` is ``a.b`` where that is one)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            # A package's own __init__ is not an import of the package by its members.
            if name and name != module and not module.startswith(name + "."):
                out.add(name)
    return out


def graph() -> dict[str, set[str]]:
    modules = all_modules()
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def test_every_module_has_a_layer():
    for module in all_modules():
        owner(module)


def test_imports_point_down_the_layers():
    wrong = []
    for module, targets in graph().items():
        level, prefix = owner(module)
        for target in targets:
            t_level, t_prefix = owner(target)
            if t_level > level:
                wrong.append(f"{module} ({LAYERS[level][0]}) imports {target} "
                             f"({LAYERS[t_level][0]})")
            elif t_level == level and LAYERS[level][2] and t_prefix != prefix:
                wrong.append(f"{module} imports its sibling package {target}")
    assert not wrong, "\n".join(sorted(wrong))


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return cycles


def test_cycle_finder_finds_a_planted_circle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    assert find_cycles(graph()) == []


@pytest.mark.parametrize("module", sorted(all_modules()))
def test_no_module_is_over_500_lines(module):
    lines = len(all_modules()[module].read_text().splitlines())
    assert lines <= MAX_LINES, f"{module} has {lines} lines"
