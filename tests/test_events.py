"""Structured events: one definition renders the text people read and the line programs parse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from smpc_offboard.app import events as daemon_events
from smpc_offboard.contracts.events import KINDS, Event, kind, last, parse, parse_line, parse_ready, ready_line

SAMPLE = kind("test.sample", "moved {what} by {dist_m:.2f} m", "warning")


def test_text_and_line_come_from_the_same_fields() -> None:
    e = SAMPLE(12.5, what="o1", dist_m=np.float64(1.23456), extra=np.array([1.0, 2.0]))
    assert e.text == "moved o1 by 1.23 m" and e.level == 30
    back = parse_line("2026-12-16 07:00:00 some-logger INFO " + e.line())
    assert back == Event("test.sample", 12.5, {"what": "o1", "dist_m": 1.23456, "extra": [1.0, 2.0]}, "warning")
    assert back is not None and back.text == e.text


def test_a_kind_needs_its_templates_fields() -> None:
    with pytest.raises(TypeError, match="dist_m"):
        SAMPLE(0.0, what="o1")


def test_non_finite_values_stay_json() -> None:
    e = SAMPLE(0.0, what="x", dist_m=math.nan, inf=math.inf)
    back = parse_line(e.line())
    assert back is not None and back["dist_m"] is None and back["inf"] == 1e308


def test_a_kind_defined_twice_differently_is_an_error_the_same_twice_is_one() -> None:
    assert kind("test.sample", "moved {what} by {dist_m:.2f} m", "warning") == SAMPLE
    with pytest.raises(ValueError, match="twice"):
        kind("test.sample", "other {what}")


def test_parse_picks_events_out_of_mixed_output() -> None:
    out = "\n".join(["READY x a=1", SAMPLE(1.0, what="a", dist_m=1.0).line(), "EVENT {broken",
                     "a log line", SAMPLE(2.0, what="b", dist_m=2.0).line()])
    assert [e["what"] for e in parse(out)] == ["a", "b"]
    assert parse(out, "phase") == [] and last(out, "test.sample")["what"] == "b"  # type: ignore[index]


def test_ready_line_round_trip() -> None:
    line = ready_line("mock-vehicle", sysid=1, offboard_local=14580)
    assert parse_ready(line) == {"program": "mock-vehicle", "sysid": "1", "offboard_local": "14580"}
    with pytest.raises(ValueError):
        parse_ready("HELLO x")


def test_every_daemon_kind_renders_from_its_own_fields() -> None:
    """Each of the daemon's kinds, given a value for each field of its template, renders."""
    kinds = [v for v in vars(daemon_events).values() if hasattr(v, "template")]
    assert len(kinds) > 20 and all(KINDS[k.name] is k for k in kinds)
    for k in kinds:
        sample = {f: 1.5 for f in k.fields}
        assert "{" not in k(0.0, **sample).text, k.name


class _YieldingOut:
    """A stdout that lets other threads run between writes, as a pipe under load does."""

    def __init__(self) -> None:
        self.parts: list[str] = []

    def write(self, s: str) -> int:
        import time

        self.parts.append(s)
        time.sleep(0)
        return len(s)

    def flush(self) -> None:
        pass


def test_event_lines_from_three_threads_stay_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    """The daemon's control loop and procedure both emit: every EVENT line must reach stdout
    whole. print() writes the text and the newline apart, so two lines could share one (a CI
    run missed an event that way); the daemon's writer holds a lock over one write."""
    import sys
    import threading

    from smpc_offboard.app.daemon import stdout_line

    out = _YieldingOut()
    monkeypatch.setattr(sys, "stdout", out)
    line = Event("status", 1.0, {"phase": "flying"}).line()

    def run() -> None:
        for _ in range(300):
            stdout_line(line)

    threads = [threading.Thread(target=run) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lines = "".join(out.parts).splitlines()
    assert len(lines) == 900 and all(ln == line for ln in lines)
