"""The folders' data flow, kept by a check of every import: grammar -> engine -> kernels, learn on
top. kernels/ imports nothing of ours, grammar/ no engine or learner, engine/ no learner, and no
two of our modules import each other, directly or through others (imports inside functions count)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# Folder -> package, as pyproject.toml maps them.
PACKAGES = {"nlimb": "nlimb", "grammar": "nlimb.grammar", "engine": "nlimb.engine", "kernels": "nlimb.kernels",
            "learn": "nlimb.learn", "assets": "nlimb.assets"}
FORBIDDEN = {
    "nlimb.kernels": ("nlimb.",),  # any of ours but kernels itself
    "nlimb.grammar": ("nlimb.engine", "nlimb.kernels", "nlimb.learn"),
    "nlimb.engine": ("nlimb.learn",),
}


def modules() -> dict[str, Path]:
    found = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).glob("*.py")):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            found[name] = path
    return found


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """Our modules that ``name`` imports, at module level or inside functions."""
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            # `from . import x` may name a module or an attribute: take the module if it is one.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


GRAPH = {name: imports_of(name, path, set(modules())) for name, path in modules().items()}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_point_one_way(package):
    own = package + "."
    bad = sorted(
        f"{name} imports {target}"
        for name, targets in GRAPH.items() if name == package or name.startswith(own)
        for target in targets
        if not (target == package or target.startswith(own)) and target.startswith(FORBIDDEN[package])
    )
    assert not bad, bad


def test_no_import_cycles():
    """Package __init__ modules re-export their own modules; a cycle through one of those is the
    package importing itself, not a layering fault, so only module-to-module edges count."""
    graph = {n: {t for t in ts if t != n.rpartition(".")[0]} for n, ts in GRAPH.items()}
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = "open"
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                cycles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, stack + [target])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles
