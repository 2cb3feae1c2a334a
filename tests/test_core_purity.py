"""The core imports no transport, thread or clock (design.md): walk its import graph."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "smpc_offboard"
CORE = ["types", "frames", "scenario", "tomlconf", "wire", "model", "missions", "chance", "limits",
        "qp", "controller", "tracker", "sources", "px4", "config", "geodesy", "policy", "events", "compiled"]
FORBIDDEN = {"pymavlink", "zenoh", "socket", "threading", "time", "datetime", "asyncio",
             "select", "subprocess", "selectors", "_thread", "signal", "multiprocessing",
             "mock_vehicle", "tools"}


def _path(mod: str) -> Path | None:
    """The file of a module given dotted below smpc_offboard ('qp.problem'), or None."""
    base = PKG.joinpath(*mod.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.exists():
            return p
    return None


def _imports(mod: str) -> tuple[set[str], set[str]]:
    """(external top-level modules, smpc_offboard modules, dotted) imported by a module."""
    path = _path(mod)
    assert path is not None
    package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    tree = ast.parse(path.read_text())
    ext, internal = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                top, _, rest = a.name.partition(".")
                (internal.add(rest) if top == "smpc_offboard" else ext.add(top))
        elif isinstance(node, ast.ImportFrom):
            if node.level > 0:
                base = package[:len(package) - (node.level - 1)]
                if node.module:
                    internal.add(".".join([*base, node.module]))
                else:
                    internal.update(".".join([*base, a.name]) for a in node.names)
            elif node.module:
                top, _, rest = node.module.partition(".")
                (internal.add(rest) if top == "smpc_offboard" else ext.add(top))
    return ext, internal


@pytest.mark.parametrize("mod", [m for m in CORE if _path(m) is not None])
def test_core_module_is_pure(mod: str) -> None:
    seen, todo = set(), [mod]
    while todo:
        m = todo.pop()
        if m in seen or not m or _path(m) is None:
            continue
        seen.add(m)
        ext, internal = _imports(m)
        bad = ext & FORBIDDEN
        assert not bad, f"{m} (reached from {mod}) imports {sorted(bad)}"
        todo.extend(internal)
        if _path(m).name == "__init__.py":  # a package: all of its modules are core
            todo.extend(f"{m}.{p.stem}" for p in _path(m).parent.glob("*.py") if p.stem != "__init__")


def test_core_list_covers_the_math() -> None:
    # Guard against the test silently checking nothing.
    present = [m for m in CORE if _path(m) is not None]
    assert {"types", "frames", "scenario", "qp", "controller", "tracker"} <= set(present)
    assert _path("qp.condensed") is not None and _path("qp.sparse") is not None


def test_the_walk_sees_relative_imports_in_a_package() -> None:
    _ext, internal = _imports("qp.problem")
    assert {"model", "tomlconf", "qp.layout"} <= internal
