"""When the guide path is planned and what its state means for the flight (pure).

The guide (core.control.guide) is planned outside the control tick: the policy asks for a
plan every guide.period_s (a `GuideRequest` in its output); the loop's worker (guide_worker.py)
or the simulator plans it and hands the `GuidePath` back in a later tick's input; the policy
gives it to the controller. When the guide says the way is blocked, or the goal covered, the
vehicle waits (the reference holds it where it is, or at the nearest free point to the goal)
and the policy says so once; if that lasts flight.blocked_hold_s, the flight ends in a Hold
(exit 4) with the reason, rather than pushing through or running out of time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from smpc_offboard.app import events as ev
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.control.guide import GuideRequest
from smpc_offboard.core.control.results import Diagnostics


@dataclass
class GuideSchedule:
    hold_after_s: float
    next_request_mono: float = -math.inf
    blocked_since_mono: float | None = None
    clear_since_mono: float | None = None
    last_state: str = ""
    CLEAR_S = 1.0   # a wait ends once the way has been clear this long (a new guide may flicker)

    def request(self, t_mono: float, t_wall: float, ctl: SmpcController, state: VehicleState,
                predictions: Sequence[ObstaclePrediction]) -> GuideRequest | None:
        """A plan to make now, when one is due (every guide.period_s while the controller has one to make)."""
        if t_mono < self.next_request_mono:
            return None
        req = ctl.guide_request(t_wall, state, predictions)
        if req is not None:
            self.next_request_mono = t_mono + ctl.cfg.guide.period_s
        return req

    def watch(self, t_mono: float, t_wall: float, d: Diagnostics) -> tuple[list[Event], str]:
        """Events for a change of the guide's state, and the reason to end the flight in a Hold
        once the way has been blocked (or the goal covered) for hold_after_s ("" otherwise)."""
        events: list[Event] = []
        state, last = d.guide, self.last_state
        self.last_state = state
        waiting = state.startswith(("blocked", "covered"))
        if waiting:
            self.clear_since_mono = None
        if waiting and self.blocked_since_mono is None:
            self.blocked_since_mono = t_mono
            why = state.replace("blocked: ", "").replace("covered: ", "the goal is covered by ")
            events.append(ev.GUIDE_BLOCKED(t_wall, why=why, hold_s=self.hold_after_s))
        elif not waiting and self.blocked_since_mono is not None:
            if self.clear_since_mono is None:
                self.clear_since_mono = t_mono
            elif t_mono - self.clear_since_mono >= self.CLEAR_S:
                events.append(ev.GUIDE_CLEAR(t_wall, waited_s=self.clear_since_mono - self.blocked_since_mono))
                self.blocked_since_mono = self.clear_since_mono = None
        if state == "detour" and last == "":
            events.append(ev.GUIDE_DETOUR(t_wall, moved_text=""))
        if self.blocked_since_mono is not None and t_mono - self.blocked_since_mono >= self.hold_after_s:
            what = state.replace("blocked: ", "the way is blocked: ").replace("covered: ", "the goal is covered by ")
            return events, f"{what} for {self.hold_after_s:g} s"
        return events, ""
