"""The dependency rule of the design.

Between the top-level packages: world, vehicle and channel import fleet, never each other; fleet
imports none of them. Inside fleet, its subpackages are layers, each importing only those below it:
model (paths, vehicle parameters) < scenario (schema and sections) < bus (keys, messages, session)
< run (launcher, recorder, metrics, viewer) < analysis (report, compare, batches) < cli.py and
api.py (the two entries on top, beside each other: the command line and the Python API for
notebooks; neither imports the other). The processes (world, vehicle, channel) use only fleet's
lower three layers. Across all four packages: no import cycle (a function's own imports count) and no
module uses another's private names (a leading underscore), so every module can be read, tested and
moved on its own."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fleet", "world", "vehicle", "channel")
LAYERS = ("model", "scenario", "bus", "run", "analysis", "cli", "api")
RANK = {"model": 0, "scenario": 1, "bus": 2, "run": 3, "analysis": 4, "cli": 5, "api": 5}  # cli and api: the top
TOP_MODULES = {"cli.py": "cli", "api.py": "api"}
PROCESS_LAYERS = {"model", "scenario", "bus"}


def imports_of(f: Path) -> list[str]:
    """Absolute module names imported by file f (``from fleet import x`` gives ``fleet.x``)."""
    out = []
    for node in ast.walk(ast.parse(f.read_text(), str(f))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out += [node.module] if node.module != "fleet" else [f"fleet.{a.name}" for a in node.names]
    return out


def imported_packages(pkg: str) -> set[tuple[str, str]]:
    out = set()
    for f in (ROOT / pkg).rglob("*.py"):
        for n in imports_of(f):
            top = n.split(".")[0]
            if top in PACKAGES and top != pkg:
                out.add((str(f.relative_to(ROOT)), top))
    return out


def layer_of_file(f: Path) -> str | None:
    parts = f.relative_to(ROOT / "fleet").parts
    if len(parts) == 1:
        return TOP_MODULES.get(parts[0])  # fleet/__init__.py and __main__.py sit outside the layers
    return parts[0]


def fleet_layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "fleet" and len(parts) > 1 else None


@pytest.mark.parametrize("pkg", PACKAGES)
def test_dependency_rule(pkg):
    allowed = set() if pkg == "fleet" else {"fleet"}
    bad = {(f, top) for f, top in imported_packages(pkg) if top not in allowed}
    assert not bad, f"forbidden imports: {sorted(bad)}"


def test_every_fleet_module_is_in_a_layer():
    subdirs = {p.name for p in (ROOT / "fleet").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert subdirs == set(LAYERS) - set(TOP_MODULES.values())
    top = {"__init__.py", "__main__.py", *TOP_MODULES}
    stray = [f.name for f in (ROOT / "fleet").glob("*.py") if f.name not in top]
    assert not stray, f"modules outside fleet's subpackages: {stray}"


def test_fleet_layers_import_only_downwards():
    bad = []
    for f in (ROOT / "fleet").rglob("*.py"):
        own = layer_of_file(f)
        if own is None:
            continue
        for n in imports_of(f):
            dep = fleet_layer(n)
            if dep in RANK and (RANK[dep] > RANK[own] or (RANK[dep] == RANK[own] and dep != own)):
                bad.append((str(f.relative_to(ROOT)), n))
    assert not bad, f"imports from a higher layer: {sorted(bad)}"


@pytest.mark.parametrize("pkg", ("world", "vehicle", "channel"))
def test_processes_use_only_the_lower_layers(pkg):
    bad = {(str(f.relative_to(ROOT)), n) for f in (ROOT / pkg).rglob("*.py") for n in imports_of(f)
           if fleet_layer(n) is not None and fleet_layer(n) not in PROCESS_LAYERS}
    assert not bad, f"process code importing fleet's run/analysis layers: {sorted(bad)}"


def test_rule_checker_sees_imports():
    # the checkers must find the allowed imports, or the tests above prove nothing
    assert any(top == "fleet" for _, top in imported_packages("vehicle"))
    layers = {fleet_layer(n) for f in (ROOT / "fleet" / "analysis").rglob("*.py") for n in imports_of(f)}
    assert {"run", "scenario"} <= layers
    assert fleet_layer("fleet.run.rrlog") == "run" and layer_of_file(ROOT / "fleet" / "cli.py") == "cli"
    assert layer_of_file(ROOT / "fleet" / "api.py") == "api" and fleet_layer("fleet.api") == "api"


# -- no import cycles, no private names across modules ------------------------------------------------
# Every import counts, a function's own (the lazy ``from vehicle.control.mpc import MPC`` of vehicle/core.py)
# as much as a module's: a cycle through a lazy import is still two modules that need each other.


def module_of(f: Path) -> str:
    parts = f.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_of(f): f for pkg in PACKAGES for f in (ROOT / pkg).rglob("*.py")}


def _with_parents(name: str) -> list[str]:
    """``a.b.c`` and the packages importing it runs (``a``, ``a.b``) that are modules of the four packages."""
    parts = name.split(".")
    return [m for m in (".".join(parts[:i]) for i in range(1, len(parts) + 1)) if m in MODULES]


def module_imports(tree: ast.AST, module: str, is_package: bool = False) -> set[str]:
    """The modules of the four packages that importing/running ``module`` (its AST ``tree``) imports."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out.update(_with_parents(a.name))
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's package (or the package itself for __init__)
                base_parts = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                base = ".".join([*base_parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            out.update(_with_parents(base))
            out.update(f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES)
    out.discard(module)
    return out


def import_graph() -> dict[str, set[str]]:
    return {m: module_imports(ast.parse(f.read_text(), str(f)), m, f.name == "__init__.py") for m, f in MODULES.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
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
    return sorted(out)


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(tree: ast.AST, module: str) -> list[str]:
    """``module.name`` for every private name (leading underscore, not a dunder) of another module of the
    four packages that ``tree`` imports (``from m import _x``) or reads through an imported module
    (``m._x``, ``import a.b`` then ``a.b._x``)."""
    aliases: dict[str, str] = {}  # a local name bound to a module of the four packages
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    aliases[a.asname] = a.name
                else:
                    aliases[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                if f"{node.module}.{a.name}" in MODULES:
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
                elif node.module in MODULES and node.module != module and _is_private(a.name):
                    out.append(f"{node.module}.{a.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            chain, base = [], node.value
            while isinstance(base, ast.Attribute):
                chain.append(base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in aliases:
                target = ".".join([aliases[base.id], *reversed(chain)])
                if target in MODULES and target != module:
                    out.append(f"{target}.{node.attr}")
    return out


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, f"import cycles (each a set of modules that import each other): {found}"


def test_no_module_uses_a_private_name_of_another():
    bad = {m: p for m, f in MODULES.items() if (p := private_uses(ast.parse(f.read_text(), str(f)), m))}
    assert not bad, f"private names used across modules: {bad}"


def test_cycle_and_private_checkers_see_what_they_look_for():
    # the real graph has the edges the checks rely on: lazy imports inside functions, submodules by name
    g = import_graph()
    assert "vehicle.control.mpc" in g["vehicle.core"]  # a function's own import
    assert "vehicle.solvers.cache" in g["vehicle.control.rti"]  # ``from vehicle.solvers import cache``
    assert "fleet.run.launcher" in g["fleet.cli"] or any(m.startswith("fleet.run") for m in g["fleet.cli"])
    # a cycle, a cycle through a lazy import, and none
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    lazy = ast.parse("def f():\n    from vehicle.core import VehicleCore\n")
    assert module_imports(lazy, "vehicle.solvers.cache") == {"vehicle", "vehicle.core"}
    assert cycles({"a": {"b"}, "b": set()}) == []
    # the private names: imported, read through a module, and a module's own (allowed)
    src = ("from vehicle.control.runner import FEAS_TOL, _violation\n"
           "from vehicle.solvers import cache\nimport vehicle.control.ocp as o\nimport vehicle.core\n"
           "x = cache._warned, o._bump, vehicle.core.VehicleCore, vehicle.core._hidden, cache.__name__\n")
    assert sorted(private_uses(ast.parse(src), "vehicle.precompile")) == [
        "vehicle.control.ocp._bump", "vehicle.control.runner._violation", "vehicle.core._hidden",
        "vehicle.solvers.cache._warned"]
    assert private_uses(ast.parse("from vehicle.control.ocp import _bump\n"), "vehicle.control.ocp") == []
