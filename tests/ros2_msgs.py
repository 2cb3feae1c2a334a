"""The .msg files zenoh-ros2-sdk reads (it fetches them with git otherwise, and this machine has
no network): written from a typestore's field definitions, for every type the bridge speaks
and every type inside them."""

from __future__ import annotations

from pathlib import Path

from rosbags.typesys.store import Nodetype

from smpc_offboard.io.ros2.schema import Schema


def _short(name: str) -> str:
    pkg, _, typ = name.split("/")
    return f"{pkg}/{typ}"


def _type(desc: tuple, deps: list[str]) -> str:  # type: ignore[type-arg]
    kind, arg = desc
    if kind == Nodetype.BASE:
        base, bound = arg
        return f"{base}<={bound}" if bound else base
    if kind == Nodetype.NAME:
        deps.append(arg)
        return _short(arg)
    inner, size = arg
    t = _type(inner, deps)
    return f"{t}[{size}]" if kind == Nodetype.ARRAY else (f"{t}[<={size}]" if size else f"{t}[]")


def msg_files(sch: Schema, root: Path) -> dict[str, str]:
    """{ros name: .msg text} of the closure of sch.types, also written as root/pkg/msg/Name.msg."""
    out: dict[str, str] = {}
    todo = list(sch.types)
    while todo:
        name = todo.pop()
        if name in out:
            continue
        consts, fields = sch.store.fielddefs[name]
        deps: list[str] = []
        lines = [f"{t} {n}={v}" for n, t, v in consts] + [f"{_type(d, deps)} {n}" for n, d in fields]
        out[name] = "\n".join(lines) + "\n"
        pkg, _, typ = name.split("/")
        (root / pkg / "msg").mkdir(parents=True, exist_ok=True)
        (root / pkg / "msg" / f"{typ}.msg").write_text(out[name])
        todo += deps
    return out
