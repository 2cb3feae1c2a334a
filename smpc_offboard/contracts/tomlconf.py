"""Frozen-dataclass configuration from TOML mappings, strictly validated.

Every section is a frozen dataclass; `load_section(cls, mapping, path)` builds it, rejecting
unknown keys and wrong types, and checking ranges given in field metadata. All problems are
collected so a bad file is reported whole, each problem naming its dotted key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration (or scenario) file is invalid. `problems` lists (key, message)."""

    def __init__(self, problems: list[tuple[str, str]], source: str = "") -> None:
        self.problems = list(problems)
        self.source = source
        where = f"{source}: " if source else ""
        lines = "; ".join(f"{k}: {m}" for k, m in self.problems)
        super().__init__(f"{where}{len(self.problems)} problem(s): {lines}")


def spec(default: Any = dataclasses.MISSING, *, doc: str = "", **checks: Any) -> Any:
    """A dataclass field with a doc string and range/shape checks.

    checks: gt, ge, lt, le (numbers and every element of vectors), shape (tuple of ints,
    -1 for any length), nonempty (bool).
    """
    md = {"doc": doc, **checks}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=md)
    if isinstance(default, list | dict):
        raise TypeError("mutable defaults are not allowed; use tuples")
    return dataclasses.field(default=default, metadata=md)


class _Problems:
    def __init__(self) -> None:
        self.items: list[tuple[str, str]] = []

    def add(self, key: str, msg: str) -> None:
        self.items.append((key, msg))


_MISSING = object()


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _shape_of(value: Any) -> tuple[int, ...]:
    if isinstance(value, tuple):
        if not value:
            return (0,)
        inner = _shape_of(value[0])
        return (len(value), *inner)
    return ()


def _convert(tp: Any, value: Any, path: str, probs: _Problems) -> Any:
    """Convert a TOML value to type `tp`; on failure record a problem and return _MISSING."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, path, probs)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            probs.add(path, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
            return _MISSING
        return value
    if origin is tuple:
        targs = get_args(tp)
        if not isinstance(value, list | tuple):
            probs.add(path, f"must be an array, got {type(value).__name__}")
            return _MISSING
        if len(targs) == 2 and targs[1] is Ellipsis:
            out: list[Any] = [_convert(targs[0], v, _join(path, i), probs) for i, v in enumerate(value)]
        else:
            if len(targs) != len(value):
                probs.add(path, f"must have {len(targs)} elements, got {len(value)}")
                return _MISSING
            out = [_convert(a, v, _join(path, i), probs) for i, (a, v) in enumerate(zip(targs, value))]
        if any(o is _MISSING for o in out):
            return _MISSING
        return tuple(out)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            probs.add(path, f"must be a table, got {type(value).__name__}")
            return _MISSING
        return _build(typing.cast(type, tp), value, path, probs)
    if tp is bool:
        if not isinstance(value, bool):
            probs.add(path, f"must be true or false, got {value!r}")
            return _MISSING
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            probs.add(path, f"must be an integer, got {value!r}")
            return _MISSING
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            probs.add(path, f"must be a number, got {value!r}")
            return _MISSING
        f = float(value)
        if not math.isfinite(f):
            probs.add(path, f"must be finite, got {value!r}")
            return _MISSING
        return f
    if tp is str:
        if not isinstance(value, str):
            probs.add(path, f"must be a string, got {value!r}")
            return _MISSING
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")


def _flat_numbers(value: Any) -> list[float]:
    if isinstance(value, tuple):
        out: list[float] = []
        for v in value:
            out.extend(_flat_numbers(v))
        return out
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)]
    return []


def _check(meta: typing.Mapping[str, Any], value: Any, path: str, probs: _Problems) -> None:
    if value is None:
        return
    shape = meta.get("shape")
    if shape is not None:
        got = _shape_of(value)
        if len(got) != len(shape) or any(s != -1 and s != g for s, g in zip(shape, got)):
            want = " x ".join("N" if s == -1 else str(s) for s in shape)
            probs.add(path, f"must have shape {want}, got {' x '.join(map(str, got)) or 'scalar'}")
            return
    if meta.get("nonempty") and isinstance(value, tuple | str) and len(value) == 0:
        probs.add(path, "must not be empty")
    nums = _flat_numbers(value)
    for name, op, word in (
        ("gt", lambda a, b: a > b, ">"),
        ("ge", lambda a, b: a >= b, ">="),
        ("lt", lambda a, b: a < b, "<"),
        ("le", lambda a, b: a <= b, "<="),
    ):
        if name in meta and any(not op(n, meta[name]) for n in nums):
            probs.add(path, f"must be {word} {meta[name]}, got {value!r}")


def _build(cls: type[T], data: dict[str, Any], path: str, probs: _Problems) -> Any:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            probs.add(_join(path, key), f"unknown key (allowed: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    ok = True
    for name, f in fields.items():
        key_path = _join(path, name)
        if name not in data:
            no_default = f.default is dataclasses.MISSING
            if no_default and f.default_factory is dataclasses.MISSING:
                probs.add(key_path, "required key is missing")
                ok = False
            continue
        v = _convert(hints[name], data[name], key_path, probs)
        if v is _MISSING:
            ok = False
            continue
        _check(f.metadata, v, key_path, probs)
        kwargs[name] = v
    if not ok:
        return _MISSING
    before = len(probs.items)
    try:
        obj = cls(**kwargs)
    except ConfigError as e:  # cross-field checks in __post_init__
        for k, m in e.problems:
            probs.add(_join(path, k) if k else path, m)
        return _MISSING
    except (ValueError, TypeError) as e:
        probs.add(path or "<root>", str(e))
        return _MISSING
    if len(probs.items) != before:
        return _MISSING
    return obj


def load_section(cls: type[T], data: dict[str, Any], path: str = "", source: str = "") -> T:
    """Build dataclass `cls` from a mapping; raise ConfigError listing every problem."""
    probs = _Problems()
    obj = _build(cls, data, path, probs)
    if probs.items or obj is _MISSING:
        raise ConfigError(probs.items or [(path, "invalid")], source)
    return typing.cast(T, obj)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a syntax error becomes a ConfigError naming the file and line."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError([("<file>", f"no such file: {p}")], str(p)) from None
    except IsADirectoryError:
        raise ConfigError([("<file>", f"{p} is a directory, not a TOML file")], str(p)) from None
    except (PermissionError, UnicodeDecodeError) as e:
        raise ConfigError([("<file>", f"cannot read {p}: {e}")], str(p)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([("<file>", f"TOML syntax error: {e}")], str(p)) from None


def describe(cls: type, prefix: str = "") -> list[str]:
    """One line per key, with type, default and doc: for `--help` and docs."""
    lines: list[str] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = _join(prefix, f.name)
        if dataclasses.is_dataclass(tp):
            lines.append(f"[{key}]")
            lines.extend(describe(tp, key))  # type: ignore[arg-type]
            continue
        default = "" if f.default is dataclasses.MISSING else f" = {f.default!r}"
        doc = f.metadata.get("doc", "")
        tname = getattr(tp, "__name__", str(tp)).replace("typing.", "")
        lines.append(f"  {key} ({tname}){default}  {doc}".rstrip())
    return lines


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """data["a"]["b"] = value for key "a.b", making the tables on the way."""
    parts = key.split(".")
    cur = data
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
        if not isinstance(cur, dict):
            raise ConfigError([(key, "is not a table")])
    cur[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """`a.b=VALUE` with VALUE parsed as a TOML value (strings may be bare)."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ConfigError([(text, "an override is KEY=VALUE")])
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def to_data(obj: Any) -> Any:
    """A config dataclass as the plain mapping load_section takes back (tuples as lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_data(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple | list):
        return [to_data(v) for v in obj]
    return obj


def with_overrides(obj: T, overrides: typing.Mapping[str, Any], source: str = "override") -> T:
    """The config `obj` with dotted keys set ({"risk.mode": "stage"}), validated as a file
    would be (unknown keys, types, ranges named)."""
    data = to_data(obj)
    for k, v in overrides.items():
        set_dotted(data, k, v)
    return load_section(type(obj), data, "", source)
