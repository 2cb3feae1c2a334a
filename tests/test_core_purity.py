"""The core imports no transport, thread or clock (design.md): walk its import graph."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "smpc_offboard"
CORE = ["types", "frames", "scenario", "tomlconf", "wire", "model", "missions", "chance",
        "qp", "controller", "tracker", "px4", "config", "geodesy"]
FORBIDDEN = {"pymavlink", "zenoh", "socket", "threading", "time", "datetime", "asyncio",
             "select", "subprocess", "selectors", "_thread", "signal", "multiprocessing",
             "mock_vehicle", "tools"}


def _imports(mod: str) -> tuple[set[str], set[str]]:
    """(external top-level modules, smpc_offboard submodules) imported by a module."""
    tree = ast.parse((PKG / f"{mod}.py").read_text())
    ext, internal = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                top = a.name.split(".")[0]
                if top == "smpc_offboard":
                    internal.add(a.name.split(".")[1])
                else:
                    ext.add(top)
        elif isinstance(node, ast.ImportFrom):
            if node.level > 0:
                if node.module:
                    internal.add(node.module.split(".")[0])
                else:
                    internal.update(a.name for a in node.names)
            elif node.module:
                top = node.module.split(".")[0]
                if top == "smpc_offboard":
                    internal.add(node.module.split(".")[1])
                else:
                    ext.add(top)
    return ext, internal


@pytest.mark.parametrize("mod", [m for m in CORE if (PKG / f"{m}.py").exists()])
def test_core_module_is_pure(mod: str) -> None:
    seen, todo = set(), [mod]
    while todo:
        m = todo.pop()
        if m in seen or not (PKG / f"{m}.py").exists():
            continue
        seen.add(m)
        ext, internal = _imports(m)
        bad = ext & FORBIDDEN
        assert not bad, f"{m} (reached from {mod}) imports {sorted(bad)}"
        todo.extend(internal)


def test_core_list_covers_the_math() -> None:
    # Guard against the test silently checking nothing.
    present = [m for m in CORE if (PKG / f"{m}.py").exists()]
    assert {"types", "frames", "scenario"} <= set(present)
