"""Fakes shared by the logic tests (never by loopback tests: those are real)."""

from __future__ import annotations


class FakeClock:
    """The loop's Clock port (app.loop.Clock) on simulated time: `monotonic` moves by
    `step_s` at each read (0: only `sleep` moves it), the wall clock is `wall_offset_s` ahead."""

    def __init__(self, t0_s: float = 100.0, step_s: float = 0.0, wall_offset_s: float = 1.0e6) -> None:
        self.t, self.step_s, self.wall_offset_s = t0_s, step_s, wall_offset_s

    def monotonic(self) -> float:
        self.t += self.step_s
        return self.t

    def wall(self) -> float:
        return self.wall_offset_s + self.t

    def perf(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds
