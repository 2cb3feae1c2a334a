"""Events: what happened, as a kind and fields, defined once and written once.

Each kind has a template for people; an event is rendered from it for the log
(`Event.text`) and serialized for programs from the same fields (`Event.line()`:
`EVENT {"kind": ..., "t": ..., ...}` on stdout, and the flight log's /smpc/event channel).
Tests and tools read events with `parse()`, never by matching log text. The READY line
that every program prints once it listens (design.md) is defined here too.

Pure: no I/O; the caller decides where an event goes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from string import Formatter
from typing import Any, Literal

Severity = Literal["debug", "info", "warning", "error", "critical"]
LOG_LEVELS: dict[str, int] = {"debug": 10, "info": 20, "warning": 30, "error": 40, "critical": 50}
EVENT_PREFIX = "EVENT "
READY_PREFIX = "READY "


def _plain(v: Any) -> Any:
    """A field value as JSON knows it: numpy scalars and arrays, tuples, non-finite floats."""
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else (1e308 if v > 0 else -1e308)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


@dataclass(frozen=True)
class EventKind:
    """A kind of event: its name, the template people read, and its severity."""

    name: str
    template: str
    severity: Severity = "info"
    fields: frozenset[str] = field(init=False)

    def __post_init__(self) -> None:
        names = {f.split(".")[0].split("[")[0] for _, f, _, _ in Formatter().parse(self.template) if f}
        object.__setattr__(self, "fields", frozenset(names))

    def __call__(self, t: float, severity: Severity | None = None, **fields: Any) -> Event:
        """An event of this kind at t (severity: this one's, unless the moment calls for another)."""
        missing = self.fields - set(fields)
        if missing:
            raise TypeError(f"event {self.name!r} needs {sorted(missing)}")
        return Event(self.name, float(t), {k: _plain(v) for k, v in fields.items()}, severity or self.severity)


KINDS: dict[str, EventKind] = {}


def kind(name: str, template: str, severity: Severity = "info") -> EventKind:
    """Define (register) a kind; names are unique across the programs (the same definition
    again, as when a module runs as __main__ and is imported too, gives the same kind)."""
    k = EventKind(name, template, severity)
    old = KINDS.get(name)
    if old is not None and old != k:
        raise ValueError(f"event kind {name!r} defined twice, differently")
    KINDS[name] = k
    return k


@dataclass(frozen=True)
class Event:
    kind: str
    t: float                       # seconds: the emitting program's clock (wall, or the mock's time)
    fields: Mapping[str, Any]
    severity: Severity = "info"

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]

    @property
    def text(self) -> str:
        k = KINDS.get(self.kind)
        if k is None:
            return f"{self.kind} {json.dumps(dict(self.fields))}"
        try:
            return k.template.format_map(dict(self.fields))
        except (KeyError, ValueError, TypeError):  # a field of another type than the template's: still say it
            return f"{self.kind} {json.dumps(dict(self.fields))}"

    @property
    def level(self) -> int:
        return LOG_LEVELS[self.severity]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "t": self.t, "severity": self.severity, **self.fields}

    def line(self) -> str:
        """The machine line: `EVENT {json}`."""
        return EVENT_PREFIX + json.dumps(self.to_dict(), separators=(",", ":"))

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Event:
        rest = {k: v for k, v in d.items() if k not in ("kind", "t", "severity")}
        sev = d.get("severity", "info")
        return Event(str(d["kind"]), float(d["t"]), rest, sev if sev in LOG_LEVELS else "info")


def parse_line(line: str) -> Event | None:
    """The event on an output line (a logger's prefix before it allowed), else None."""
    i = line.find(EVENT_PREFIX + "{")
    if i < 0:
        return None
    try:
        d = json.loads(line[i + len(EVENT_PREFIX):])
    except ValueError:
        return None
    return Event.from_dict(d) if isinstance(d, dict) and "kind" in d and "t" in d else None


def parse(text: str | Iterable[str], kind: str | None = None) -> list[Event]:
    """Every event in a program's output, optionally of one kind."""
    lines = text.splitlines() if isinstance(text, str) else text
    out = [e for e in (parse_line(ln) for ln in lines) if e is not None]
    return out if kind is None else [e for e in out if e.kind == kind]


def last(text: str | Iterable[str], kind: str) -> Event | None:
    evs = parse(text, kind)
    return evs[-1] if evs else None


def ready_line(program: str, **fields: object) -> str:
    """`READY <program> key=value ...`: printed once when a program listens (design.md)."""
    return READY_PREFIX + program + "".join(f" {k}={v}" for k, v in fields.items())


def parse_ready(line: str) -> dict[str, str]:
    """`READY prog a=1 b=x` -> {'program': 'prog', 'a': '1', 'b': 'x'}."""
    parts = line.split()
    if len(parts) < 2 or parts[0] != READY_PREFIX.strip():
        raise ValueError(f"not a READY line: {line!r}")
    out = {"program": parts[1]}
    for p in parts[2:]:
        k, _, v = p.partition("=")
        out[k] = v
    return out
