"""The ROS 2 bridge in a process of its own (`ros2.isolation = "process"`, the default; docs/ros2.md).

Why: CPython runs one thread at a time, and the bridge's work is Python through and through
(rosbags' CDR, the codec, the feed's checks). In the daemon's process that work holds the
interpreter when a control tick wants it: the ROS 2 demo's tick p99 was 16-28 ms against the
native demo's 5.6 ms, and a flood of 2,000 Detection3DArray/s added more (docs/ros2.md). In a
child process (`child.py`) the decoding runs beside the tick, not in its way (the tick first
by the loop thread's own claim on the CPU).

This is the daemon's side, `Ros2Process`, with Ros2Bridge's interface (`open`, `offer`,
`stats_dict`, `close`). A receive thread applies each batch of checked detections to the
tracker (`ObstacleFeed.add_checked`, each after any running tick) and asks for the next; an
output thread sends, every 1 / publish_hz, what the bridge publishes from, one message in
flight (a slow child skips periods rather than filling the pipe). If the child dies, the
daemon says `ros2_lost` once and flies on: its feed, silent, is handled as any silent feed.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import threading
import time
from collections import Counter
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from smpc_offboard.contracts.events import Event, kind
from smpc_offboard.contracts.types import Detection, TrackEstimate, VehicleState
from smpc_offboard.io.ros2.bridge import ROS2_SUMMARY, every, ready_event
from smpc_offboard.io.ros2.child import child_main
from smpc_offboard.io.ros2.config import Ros2Config

log = logging.getLogger(__name__)

ROS2_LOST = kind("ros2_lost", "the ROS 2 bridge's process ended (exit {exit_code}): no more ROS 2 detections "
                 "or outputs; the obstacle feed's silence is handled as any silence is", "error")
ROS2_CLOSED = kind("ros2_closed", "the ROS 2 bridge's process closed on its own (SIGTERM): no more ROS 2 "
                   "detections or outputs", "warning")
START_S = 30.0    # beyond the router's connect timeout: the child's interpreter and imports
CLOSE_S = 5.0     # the child's own close (its node's tokens undeclared), then it is killed


class Ros2Process:
    """The daemon's side of the bridge's process."""

    def __init__(self, cfg: Ros2Config, feed: Any, *, vehicle_state: Callable[[], tuple[VehicleState | None, float]]
                 | None = None, gate: Any = None, emit: Callable[[Event], None] | None = None,
                 wall_clock: Callable[[], float] = time.time, hardware_id: str = "") -> None:
        self.cfg, self.feed, self.vehicle_state, self.gate, self.emit = cfg, feed, vehicle_state, gate, emit
        self.wall, self.hardware_id = wall_clock, hardware_id
        self._latest: dict[str, bytes] = {}
        self._send_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._child: dict[str, Any] = {}
        self.accepted = self.late = self.skipped = 0   # of what the child forwarded: taken, refused; outputs skipped
        self.failures: Counter[str] = Counter()
        self._out_credit = threading.Event()            # set: the child answered the last outputs
        self._out_credit.set()
        self._closing, self._closed = threading.Event(), threading.Event()
        self._threads: list[threading.Thread] = []
        self._conn: Connection | None = None
        self.proc: Any = None
        self.inputs = "nothing"

    # --- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Start the child and wait for its node (ConnectionError: no router, a bad config)."""
        ctx = mp.get_context("spawn")   # a fresh interpreter: nothing of the daemon's threads or sessions
        self._conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(target=child_main, name="smpc-ros2", daemon=True,
                                args=(child_conn, self.cfg, self.feed.prefix, self.feed.checks, self.hardware_id))
        try:
            self.proc.start()
        except OSError as e:
            raise ConnectionError(f"ros2: cannot start the bridge's process: {e}") from None
        finally:
            child_conn.close()
        msg = self._first_message()
        if msg[0] == "error":
            self.proc.join(CLOSE_S)
            self._conn.close()
            raise ConnectionError(msg[1])
        self.inputs = msg[1]
        for target, name in ((self._receive, "ros2-receive"), (self._send_outputs, "ros2-outputs")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        if self.emit is not None:
            self.emit(ready_event(self.cfg, self.wall(), self.inputs))

    def _first_message(self) -> tuple[Any, ...]:
        assert self._conn is not None
        wait_s = self.cfg.connect_timeout_s + START_S
        try:
            if self._conn.poll(wait_s):
                return tuple(self._conn.recv())
            why = f"did not start within {wait_s:g} s"
        except EOFError:
            self.proc.join(CLOSE_S)
            why = f"ended at start (exit {self.proc.exitcode})"
        self._stop_child()
        self._conn.close()
        raise ConnectionError(f"ros2: the bridge's process {why}")

    def close(self) -> None:
        self._closing.set()
        if self._send_lock.acquire(timeout=CLOSE_S):   # never blocks on a child that stopped reading
            try:
                with contextlib.suppress(OSError, ValueError):
                    self._send_raw(("close",))
            finally:
                self._send_lock.release()
        self._closed.wait(CLOSE_S)
        self._stop_child()
        for th in self._threads:
            th.join(2.0)
        if self._conn is not None:
            self._conn.close()
        if self.emit is not None:
            self.emit(ROS2_SUMMARY(self.wall(), **self.stats_dict()))

    def _stop_child(self) -> None:
        self.proc.join(CLOSE_S if self.proc.is_alive() and self._closed.is_set() else 0.1)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)

    # --- in ----------------------------------------------------------------------------------
    def _receive(self) -> None:
        """Batches into the tracker; the child's counts."""
        assert self._conn is not None
        clean = False   # the child said "closed" (told to, or by SIGTERM)
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            except Exception as e:  # a message we cannot unpickle: counted, the stream read on
                self._failed("receive", e)
                with contextlib.suppress(OSError, ValueError):
                    self._send(("ack",))   # were it a batch, the child would wait for this for ever
                continue
            if msg[0] == "det":
                self._apply(msg[1])
            else:   # "stats", "closed"
                with self._stats_lock:
                    self._child = msg[1]
                self._out_credit.set()
                if msg[0] == "closed":
                    clean = True
                    break
        self._closed.set()
        if self._closing.is_set() or self.emit is None:
            return
        if clean:
            self.emit(ROS2_CLOSED(self.wall()))
        else:
            self.proc.join(2.0)
            code = self.proc.exitcode
            self.emit(ROS2_LOST(self.wall(), exit_code="unknown" if code is None else code))

    def _apply(self, batch: list[Detection | TrackEstimate]) -> None:
        took = late = 0
        for d in batch:
            if self.gate is not None:
                self.gate.wait_idle()   # each after any running tick: the batch never runs into one
            try:
                ok = self.feed.add_checked(d)
            except Exception as e:  # a bug must not stop the bridge's input: counted
                self._failed("apply", e)
                continue
            took += ok
            late += not ok
        with self._stats_lock:
            self.accepted += took
            self.late += late
        with contextlib.suppress(OSError, ValueError):
            self._send(("ack",))

    # --- out ---------------------------------------------------------------------------------
    def offer(self, what: str, payload: bytes) -> None:
        """As Ros2Bridge.offer: kept (on the control loop's thread), sent at publish_hz."""
        self._latest[what] = payload

    def _send_outputs(self) -> None:
        every(1.0 / self.cfg.publish_hz, self._closing, self.gate, self._outputs_once)

    def _outputs_once(self) -> bool:
        if not self._out_credit.is_set():   # the child has not answered the last: skip this period
            with self._stats_lock:
                self.skipped += 1
            return True
        try:
            now = time.monotonic()
            st, age = self.vehicle_state() if self.vehicle_state is not None else (None, float("inf"))
            msg = ("out", dict(self._latest), st, age, self.feed.stats_dict(), self.feed.accept_age_s(now), now)
            self._out_credit.clear()
            self._send(msg)
        except (OSError, ValueError):   # the child is gone (_receive says so)
            return False
        except Exception as e:  # one bad output must not stop the others
            self._failed("outputs", e)
            self._out_credit.set()
        return True

    def _send(self, msg: tuple[Any, ...]) -> None:
        with self._send_lock:
            self._send_raw(msg)

    def _send_raw(self, msg: tuple[Any, ...]) -> None:
        assert self._conn is not None
        self._conn.send(msg)

    def _failed(self, where: str, e: Exception) -> None:
        with self._stats_lock:
            first = where not in self.failures
            self.failures[where] += 1
        if first:
            log.warning("ros2: %s failed: %s: %s (further ones counted)", where, type(e).__name__, e)

    def stats_dict(self) -> dict[str, Any]:
        """The child's counts, with what the tracker took of them (`accepted`, `late`), the
        output periods skipped for a slow child and the failures here."""
        with self._stats_lock:
            d = {"received": 0, "rejected_messages": 0, "rejected": {}, "detections": 0, "empty": 0, "shed": 0,
                 "published": 0, "forwarded": 0, "overflow": 0, "pending": 0, "checks_rejected": {},
                 "child_failures": {}, **self._child}
            d.update(accepted=self.accepted, late=self.late, skipped_outputs=self.skipped,
                     failures=dict(self.failures))
        return d
