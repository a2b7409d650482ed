"""The dependency rule of the design.

Between the top-level packages: world, vehicle and channel import fleet, never each other; fleet
imports none of them. Inside fleet, its subpackages are layers, each importing only those below it:
model (paths, vehicle parameters) < scenario (schema and sections) < bus (keys, messages, session)
< run (launcher, recorder, metrics, viewer) < analysis (report, compare, batches) < cli.py and
api.py (the two entries on top, beside each other: the command line and the Python API for
notebooks; neither imports the other). The processes (world, vehicle, channel) use only fleet's
lower three layers."""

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
