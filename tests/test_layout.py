"""The dependency rule of the design: world, vehicle and channel import fleet, never each other;
fleet imports none of them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fleet", "world", "vehicle", "channel")


def imported_packages(pkg: str) -> set[tuple[str, str]]:
    out = set()
    for f in (ROOT / pkg).rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for n in names:
                top = n.split(".")[0]
                if top in PACKAGES and top != pkg:
                    out.add((str(f.relative_to(ROOT)), top))
    return out


@pytest.mark.parametrize("pkg", PACKAGES)
def test_dependency_rule(pkg):
    allowed = set() if pkg == "fleet" else {"fleet"}
    bad = {(f, top) for f, top in imported_packages(pkg) if top not in allowed}
    assert not bad, f"forbidden imports: {sorted(bad)}"


def test_rule_checker_sees_imports():
    # the checker itself must find the allowed imports, or the test above proves nothing
    assert any(top == "fleet" for _, top in imported_packages("vehicle"))
