"""The house's rules (DESIGN.md "Layers"), checked on the source's syntax trees.

* Dependency direction: cli -> defs -> lib <- sim (cli may call sim); ``definitions`` sits above
  ``defs`` (only cli and the workspace load it). Every import counts, also those inside functions.
* No import circle between the package's modules (function-level imports included).
* No module takes another module's underscore names (package, benchmarks and tests alike).
* No module of the package or the benchmarks over 400 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = "kneenav_pipeline"
MAX_LINES = 400

# layer -> the layers it may import (config, errors-free helpers at the top level are shared)
ALLOWED = {
    "lib": {"lib", "config"},
    "sim": {"sim", "lib", "config"},
    "defs": {"defs", "lib", "sim", "config"},     # sim's evaluation of simulated sessions (sim sits beside lib)
    "definitions": {"definitions", "defs", "lib", "config"},
    "cli": {"cli", "definitions", "defs", "lib", "sim", "config"},
    "config": {"config", "lib"},
    "__init__": {"__init__"},
    "__main__": {"__main__", "cli"},
}


def _sources(*tops: str) -> list[Path]:
    out = []
    for top in tops:
        base = ROOT / top
        out += sorted(p for p in base.rglob("*.py") if "__pycache__" not in p.parts)
    return out


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def imports_of(path: Path) -> list[tuple[str, list[str], int]]:
    """(absolute module imported, names taken from it, line) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    me = module_name(path)
    pkg = me if _is_package(path) else me.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, [a.name for a in node.names], node.lineno))
    return out


def layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != PKG:
        return None
    if len(parts) == 1:
        return "__init__"
    # params.py holds the config layer's schemas (split from config.py, the loader)
    return "config" if parts[1] == "params" else parts[1]


def _resolve(mod: str, names: list[str], known: set[str]) -> list[str]:
    """The package modules an import statement reaches (``from pkg import submodule`` included)."""
    hits = [f"{mod}.{n}" for n in names if f"{mod}.{n}" in known]
    if mod in known and len(hits) < len(names):
        hits.append(mod)
    return hits or ([mod] if mod in known else [])


def graph() -> dict[str, set[str]]:
    files = _sources(PKG)
    known = {module_name(p) for p in files}
    edges = {}
    for p in files:
        me = module_name(p)
        edges[me] = set()
        for mod, names, _ in imports_of(p):
            for target in _resolve(mod, names, known):
                if target != me:
                    edges[me].add(target)
    return edges


# defs may reach into sim only for the evaluation of simulated sessions (their ground truth)
DEFS_MAY_USE_SIM = {f"{PKG}.sim.evaluation"}


def test_imports_follow_the_layers():
    bad = []
    for me, targets in graph().items():
        for t in targets:
            if layer(t) not in ALLOWED[layer(me)]:
                bad.append(f"{me} imports {t} ({layer(me)} may import {sorted(ALLOWED[layer(me)])})")
            elif layer(me) == "defs" and layer(t) == "sim" and t not in DEFS_MAY_USE_SIM:
                bad.append(f"{me} imports {t} (defs may use only {sorted(DEFS_MAY_USE_SIM)} of sim)")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_circle():
    edges = graph()
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for t in sorted(edges.get(node, ())):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[node] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n, [])
    assert not cycles, "\n".join(cycles)


def test_no_foreign_underscore_names():
    files = _sources(PKG, "benchmarks", "tests")
    bad = []
    for p in files:
        me = module_name(p)
        for mod, names, line in imports_of(p):
            if not (mod.startswith(PKG) or mod.startswith("benchmarks") or mod.startswith("tests")):
                continue
            if mod == me:
                continue
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{p.relative_to(ROOT)}:{line} takes {n} from {mod}")
            if any(part.startswith("_") and not part.startswith("__") for part in mod.split(".")):
                bad.append(f"{p.relative_to(ROOT)}:{line} imports the private module {mod}")
    # and through a module object: ``from pkg import mod`` then ``mod._name``
    known = {module_name(p) for p in files}
    for p in files:
        tree = ast.parse(p.read_text(encoding="utf-8"), str(p))
        modules = {}
        for mod, names, _ in imports_of(p):
            for n in names:
                if f"{mod}.{n}" in known:
                    modules[n] = f"{mod}.{n}"
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                modules.update({a.asname: a.name for a in node.names if a.asname and a.name in known})
            elif isinstance(node, ast.ImportFrom):
                modules.update({a.asname: modules.get(a.name) for a in node.names if a.asname and a.name in modules})
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{p.relative_to(ROOT)}:{node.lineno} takes {node.attr} from {modules[node.value.id]}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("top", [PKG, "benchmarks"])
def test_no_module_over_400_lines(top):
    long = {str(p.relative_to(ROOT)): n for p in _sources(top)
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert not long, long
