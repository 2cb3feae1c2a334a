"""The house rules a newcomer can rely on (issue 28): in the product's packages a class stays
under 300 lines and a function under 80."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("smpc_offboard", "mock_vehicle")


def _defs() -> list[tuple[str, str, int]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                    kind = "class" if isinstance(node, ast.ClassDef) else "function"
                    out.append((f"{path.relative_to(ROOT)}:{node.name}", kind, node.end_lineno - node.lineno + 1))
    return out


def test_classes_and_functions_stay_small() -> None:
    defs = _defs()
    assert len(defs) > 500   # the walk sees the packages
    too_long = [(name, n) for name, kind, n in defs if n > (300 if kind == "class" else 80)]
    assert not too_long, too_long


@pytest.mark.parametrize("limit", [300])
def test_the_rule_would_catch_a_long_class(limit: int) -> None:
    tree = ast.parse("class Big:\n" + "    x = 1\n" * limit)
    node = tree.body[0]
    assert node.end_lineno - node.lineno + 1 > limit
