"""The control tick's priority over the daemon's other Python threads.

CPython runs one thread at a time: a thread that takes the interpreter in the middle of a
tick (the obstacle feed decoding a detection, the flight log encoding a record, the
publisher) lengthens the tick by its whole piece of work. With a TickGate, those threads
wait while a tick runs before they start their next piece of work (at most `max_wait_s`,
so that nothing starves); the ticks take 1-2 ms of every 20, so they are deferred, not
slowed. The link's receive thread is not gated: it is where the tick's state comes from.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager


class TickGate:
    def __init__(self, max_wait_s: float = 0.01) -> None:
        self.max_wait_s = max_wait_s
        self._cond = threading.Condition()
        self._busy = False
        self.waits = 0  # background pieces of work deferred (for the summary)

    @contextmanager
    def tick(self) -> Iterator[None]:
        with self._cond:
            self._busy = True
        try:
            yield
        finally:
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def wait_idle(self) -> None:
        """Called by a background thread before a piece of work: returns once no tick runs."""
        if not self._busy:  # the common case, without the lock
            return
        with self._cond:
            if self._busy:
                self.waits += 1
                self._cond.wait_for(lambda: not self._busy, self.max_wait_s)


class NoGate:
    """No priority: every thread as CPython schedules it."""

    waits = 0

    @contextmanager
    def tick(self) -> Iterator[None]:
        yield

    def wait_idle(self) -> None:
        pass
