"""Child programs for the demo and the loopback tests: free ports, READY lines, events, clean stops.

Every program prints `READY <program> key=value ...` once it is listening (design.md) and
its events as `EVENT {json}` lines (smpc_offboard.contracts.events), which `Child.events` and
`Child.wait_event` read.
`start_child` runs `sys.executable -m MODULE ...` from the repository root, waits for that
line within a deadline (a timeout raises, it never skips) and `Child.stop` ends it by pid.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from smpc_offboard.contracts.events import Event, parse_line, parse_ready

REPO_ROOT = Path(__file__).resolve().parents[1]


class ChildError(RuntimeError):
    pass


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_seconds(text: str) -> tuple[float, float]:
    """argparse type of a START:SECONDS window (an outage, a telemetry gap)."""
    import argparse

    try:
        a, b = text.split(":")
        start, dur = float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"wants START:SECONDS, got {text!r}") from None
    if start < 0 or dur <= 0:
        raise argparse.ArgumentTypeError("START >= 0 and SECONDS > 0")
    return start, dur


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    """Wait for a condition (polled); a timeout raises AssertionError (a failed test, never a skip)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(poll_s)


def stop_on_signals() -> threading.Event:
    """An event set on SIGINT or SIGTERM (the children's way to stop: loops run until it is set)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def free_ports(n: int, kind: str = "udp") -> list[int]:
    """n distinct free ports (held open together so they differ)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[str]
    ready: dict[str, str] = field(default_factory=dict)
    lines: deque[str] = field(default_factory=lambda: deque(maxlen=5000))
    _reader: threading.Thread | None = None
    _cond: threading.Condition = field(default_factory=threading.Condition)
    echo: bool = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
            if self.echo:
                sys.stderr.write(f"[{self.name}] {line}")
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, predicate_text: str, timeout_s: float) -> str:
        """Wait for an output line containing the text; raise ChildError on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                items = list(self.lines)
                for line in items[seen:]:
                    if predicate_text in line:
                        return line
                seen = len(items)
                if self.proc.poll() is not None and not (self._reader and self._reader.is_alive()):
                    raise ChildError(f"{self.name} exited ({self.proc.returncode}) before "
                                     f"{predicate_text!r}; last output:\n" + "\n".join(items[-30:]))
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ChildError(f"{self.name}: no {predicate_text!r} within {timeout_s} s; "
                                     "last output:\n" + "\n".join(items[-30:]))
                self._cond.wait(min(left, 0.2))

    def wait_ready(self, timeout_s: float = 30.0) -> Child:
        """Wait for the READY line and parse it into `ready`; a child that fails to say it is stopped."""
        try:
            line = self.wait_for("READY ", timeout_s)
        except ChildError:
            self.stop(2.0)
            raise
        self.ready = parse_ready(line[line.index("READY "):].strip())
        return self

    def output(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def events(self, kind: str | None = None) -> list[Event]:
        """The structured events the child printed so far (EVENT lines), optionally of one kind."""
        with self._cond:
            items = list(self.lines)
        evs = [e for e in (parse_line(ln) for ln in items) if e is not None]
        return evs if kind is None else [e for e in evs if e.kind == kind]

    def wait_event(self, kind: str, timeout_s: float, where: Callable[[Event], bool] | None = None) -> Event:
        """Wait for an event of this kind (and condition); raise ChildError on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                items = list(self.lines)
                for line in items[seen:]:
                    ev = parse_line(line)
                    if ev is not None and ev.kind == kind and (where is None or where(ev)):
                        return ev
                seen = len(items)
                if self.proc.poll() is not None and not (self._reader and self._reader.is_alive()):
                    raise ChildError(f"{self.name} exited ({self.proc.returncode}) before event {kind!r}; "
                                     "last output:\n" + "\n".join(items[-30:]))
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ChildError(f"{self.name}: no event {kind!r} within {timeout_s} s; last output:\n"
                                     + "\n".join(items[-30:]))
                self._cond.wait(min(left, 0.2))

    def send_signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, sig)

    def stop(self, timeout_s: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """SIGTERM by pid, then SIGKILL after the timeout; returns the exit code."""
        if self.proc.poll() is None:
            self.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.send_signal(signal.SIGKILL)
                self.proc.wait(5.0)
        if self._reader is not None:
            self._reader.join(2.0)
        return int(self.proc.returncode)


def spawn_child(name: str, module: str, args: list[str], *, env: dict[str, str] | None = None,
                echo: bool = False) -> Child:
    """Start `python -m module args` from the repo root, without waiting: `Child.wait_ready`
    waits for its READY line (so that children that need not wait for each other start together)."""
    full_env = dict(os.environ)
    full_env["PYTHONUNBUFFERED"] = "1"
    full_env.setdefault("MAVLINK20", "1")
    if env:
        full_env.update(env)
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=REPO_ROOT, env=full_env,
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        bufsize=1,
    )
    child = Child(name, proc, echo=echo)
    child._reader = threading.Thread(target=child._read, name=f"read-{name}", daemon=True)
    child._reader.start()
    return child


def start_child(name: str, module: str, args: list[str], *, ready_timeout_s: float = 30.0,
                env: dict[str, str] | None = None, echo: bool = False) -> Child:
    """Start `python -m module args` from the repo root and wait for its READY line."""
    return spawn_child(name, module, args, env=env, echo=echo).wait_ready(ready_timeout_s)


class Children:
    """A group of children stopped in reverse start order (context manager)."""

    def __init__(self) -> None:
        self.items: list[Child] = []

    def add(self, c: Child) -> Child:
        self.items.append(c)
        return c

    def stop_all(self) -> dict[str, int]:
        codes = {}
        for c in reversed(self.items):
            codes[c.name] = c.stop()
        return codes

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
