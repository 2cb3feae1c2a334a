"""The layers keep their promises (docs/design.md, "Layers"): walk each module's imports.

- `core/` and `contracts/` import no transport, thread or clock, and nothing of `io/` or `app/`;
- `contracts/` imports nothing of `core/` (the mock and the tools share it without the maths);
- the pure parts of the program (`app.policy`, `app.procedure`) import no transport, thread or clock;
- `mock_vehicle` imports only the product's contracts;
- nothing imports `mock_vehicle` or `tools` from the product.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "smpc_offboard"
FORBIDDEN = {"pymavlink", "zenoh", "socket", "threading", "time", "datetime", "asyncio",
             "select", "subprocess", "selectors", "_thread", "signal", "multiprocessing",
             "mock_vehicle", "tools"}


def _modules(folder: Path, package: str) -> list[str]:
    return sorted(package + "." + ".".join(p.relative_to(folder).with_suffix("").parts).removesuffix(".__init__")
                  .rstrip(".") for p in folder.rglob("*.py"))


def _path(mod: str) -> Path | None:
    base = ROOT.joinpath(*mod.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.exists():
            return p
    return None


def _imports(mod: str) -> tuple[set[str], set[str]]:
    """(external top-level modules, modules of this repository (dotted)) a module imports."""
    path = _path(mod)
    assert path is not None, mod
    package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    ext, internal = set(), set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level > 0:
                base = ".".join(package[:len(package) - (node.level - 1)])
                names = [f"{base}.{node.module}" if node.module else base]
                names += [f"{names[0]}.{a.name}" for a in node.names]
            elif node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for n in names:
            top = n.partition(".")[0]
            if top in ("smpc_offboard", "mock_vehicle", "tools"):
                internal.add(n)
                ext.add(top) if top != "smpc_offboard" else None
            else:
                ext.add(top)
    return ext, {m for m in internal if _path(m) is not None}


def _reach(mod: str) -> set[str]:
    seen, todo = set(), [mod]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo.extend(_imports(m)[1])
    return seen


CORE = _modules(PKG / "core", "smpc_offboard.core") + _modules(PKG / "contracts", "smpc_offboard.contracts")
PURE_APP = ["smpc_offboard.app.policy", "smpc_offboard.app.procedure", "smpc_offboard.app.guiding",
            "smpc_offboard.app.fleet"]


@pytest.mark.parametrize("mod", CORE + [m for m in PURE_APP if _path(m) is not None])
def test_pure_module_imports_no_transport_thread_or_clock(mod: str) -> None:
    for m in _reach(mod):
        bad = _imports(m)[0] & FORBIDDEN
        assert not bad, f"{m} (reached from {mod}) imports {sorted(bad)}"
        if mod in CORE:
            assert not m.startswith(("smpc_offboard.io", "smpc_offboard.app")), f"{mod} reaches {m}"


@pytest.mark.parametrize("mod", _modules(PKG / "contracts", "smpc_offboard.contracts"))
def test_contracts_do_not_need_the_core(mod: str) -> None:
    assert not [m for m in _reach(mod) if m.startswith("smpc_offboard.core")]


@pytest.mark.parametrize("mod", _modules(ROOT / "mock_vehicle", "mock_vehicle"))
def test_the_mock_shares_only_the_contracts(mod: str) -> None:
    theirs = {m for m in _imports(mod)[1] if m.startswith("smpc_offboard")}
    assert all(m.startswith("smpc_offboard.contracts") for m in theirs), f"{mod} imports {sorted(theirs)}"


def test_the_walk_sees_what_it_should() -> None:
    # guard against a test that silently checks nothing
    assert {"smpc_offboard.core.qp.problem", "smpc_offboard.core.control.controller",
            "smpc_offboard.contracts.scenario"} <= set(CORE)
    ext, internal = _imports("smpc_offboard.core.qp.problem")
    assert "scipy" in ext and "smpc_offboard.core.model" in internal
    assert "smpc_offboard.core.model" in _reach("smpc_offboard.core.control.controller")
    assert "zenoh" in _imports("smpc_offboard.io.zenoh_feed")[0]
