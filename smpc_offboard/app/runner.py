"""The daemon's main thread: steps the flight procedure (procedure.py) at 20 Hz and carries
out what it says through the link.

What the procedure needs from the ticks (the goal, no progress, leaving OFFBOARD) comes from
the control loop's thread: `TickFlags` latches it there and wakes the runner. A command is
sent and its ACK awaited here (blocking is fine: the control loop streams on its own thread),
and the procedure is stepped again at once with the reply, so that the HEARTBEAT's
confirmation is looked for from the moment the ACK came.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

from smpc_offboard.app.loop import Clock
from smpc_offboard.app.policy import TickOutput
from smpc_offboard.app.procedure import (
    Command,
    Ending,
    Phase,
    Procedure,
    ProcedureInput,
    ProcedureOutput,
    Reply,
    StartFlight,
    mavlink_command,
)
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import VehicleState


class LinkPort(Protocol):
    """What the runner needs of the vehicle link (VehicleLink has it)."""

    def state(self) -> tuple[VehicleState | None, float]: ...
    def mode(self) -> tuple[str, bool, float]: ...
    def landed_state(self) -> int | None: ...
    def health(self) -> tuple[int | None, int | None]: ...
    def command(self, cmd: int, *params: float) -> int | None: ...


class TracksPort(Protocol):
    def track_count(self) -> int: ...


class TickFlags:
    """The ticks' goal, no progress and leaving OFFBOARD, latched on the loop's thread until
    the next flight starts; `wake` is set when one is first seen (and by a stop)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.wake = threading.Event()
        self.goal = False
        self.no_progress = False
        self.hold_reason = ""
        self.left_offboard: str | None = None

    def on_tick(self, out: TickOutput) -> None:
        with self._lock:
            new = ((out.goal_reached and not self.goal) or (out.no_progress and not self.no_progress)
                   or (out.phase is Phase.PASSIVE and self.left_offboard is None))
            self.goal |= out.goal_reached
            if out.no_progress and not self.no_progress:
                self.hold_reason = out.reason
            self.no_progress |= out.no_progress
            if out.phase is Phase.PASSIVE and self.left_offboard is None:
                self.left_offboard = out.reason
        if new:
            self.wake.set()

    def new_flight(self) -> None:
        with self._lock:
            self.goal, self.no_progress, self.left_offboard, self.hold_reason = False, False, None, ""

    def read(self) -> tuple[bool, bool, str | None, str]:
        with self._lock:
            return self.goal, self.no_progress, self.left_offboard, self.hold_reason


class ProcedureRunner:
    RATE_HZ = 20.0

    def __init__(self, procedure: Procedure, link: LinkPort, feed: TracksPort | None, clock: Clock,
                 flags: TickFlags, stop: threading.Event, *, emit: Callable[[Event], None],
                 set_phase: Callable[[Phase, str], None], start_flight: Callable[[StartFlight], None]) -> None:
        self.procedure, self.link, self.feed, self.clock = procedure, link, feed, clock
        self.flags, self.stop = flags, stop
        self.emit, self.set_phase, self.start_flight = emit, set_phase, start_flight

    def run(self) -> Ending:
        """Step the procedure until it is over."""
        reply: Reply | None = None
        while True:
            out = self.procedure.step(self.read(reply))
            reply = None
            self.apply(out)
            if out.ending is not None:
                return out.ending
            if out.command is not None:
                reply = Reply(self.carry_out(out.command))
                continue  # the reply is looked at now, not a period later
            self.flags.wake.wait(1.0 / self.RATE_HZ)
            self.flags.wake.clear()

    def read(self, reply: Reply | None) -> ProcedureInput:
        """What the link, the feed and the ticks say now."""
        st, age = self.link.state()
        mode, armed, _ = self.link.mode()
        est, battery = self.link.health()
        goal, stuck, left, hold_reason = self.flags.read()
        return ProcedureInput(self.clock.monotonic(), self.clock.wall(), st, age, mode, armed,
                              self.link.landed_state(), est, battery, self.feed is not None,
                              self.feed.track_count() if self.feed is not None else 0, reply, goal, stuck, left,
                              self.stop.is_set(), hold_reason)

    def apply(self, out: ProcedureOutput) -> None:
        for e in out.events:
            self.emit(e)
        if out.start_flight is not None:
            self.flags.new_flight()
            self.start_flight(out.start_flight)  # before the phase: a flying tick needs its flight
        for phase, why in out.moves:
            self.set_phase(phase, why)

    def carry_out(self, c: Command) -> int | None:
        """Send the command (with the link's retries on a missing ACK); its MAV_RESULT or None."""
        cmd, params = mavlink_command(c)
        return self.link.command(cmd, *params)
