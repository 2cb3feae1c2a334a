"""The ROS 2 bridge in a process of its own (`ros2.isolation = "process"`, the default).

Why: CPython runs one thread at a time, and the bridge's work is Python through and through
(rosbags' CDR, the codec, the feed's checks). In the daemon's process that work holds the
interpreter when a control tick wants it: measured on environment 1, the ROS 2 demo's tick
p99 was 16-28 ms against the native demo's 5.6 ms, and a flood of 2,000 Detection3DArray/s
added 4-7 ms more (docs/ros2.md). In a child process the decoding runs beside the tick, not
in its way, at a lower scheduling priority (`NICE`).

The split: the child runs `Ros2Bridge` whole (the node, the inbox, the codec) with a
`ForwardingFeed` in place of the obstacle feed: the feed's own checks (`FeedChecks`, the
same code) run there, and what passes waits (at most `DEPTH` per obstacle: a flood's older
ones are pushed out, counted) until the daemon takes a batch, the obstacles in turn. The daemon's side
(`Ros2Process`) applies each batch to the tracker between ticks and asks for the next one
(one batch in flight: a flood backs up in the child, never in the daemon). Every
1 / publish_hz the daemon sends what the bridge publishes from (its latest state, plan and
tracks, the vehicle's pose, the feed's figures); the child publishes them and answers with
its counts. If the child dies, the daemon says so once and flies on: its feed, silent, is
handled as any silent feed is.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from smpc_offboard.contracts.events import Event, kind
from smpc_offboard.contracts.types import Detection, TrackEstimate, VehicleState
from smpc_offboard.io.ros2.bridge import ROS2_SUMMARY, Ros2Bridge, ready_event
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.zenoh_feed import FeedChecks

log = logging.getLogger(__name__)

ROS2_LOST = kind("ros2_lost", "the ROS 2 bridge's process ended (exit {exit_code}): no more ROS 2 detections "
                 "or outputs; the obstacle feed's silence is handled as any silence is", "error")
NICE = 5          # the child's scheduling priority below the daemon's: the tick first on a busy core
BATCH = 64        # the most detections the daemon takes at once (between two ticks)
DEPTH = 8         # detections of one obstacle waiting for the daemon at most (a flood's older ones go)
START_S = 30.0    # beyond the router's connect timeout: the child's interpreter and imports


class ForwardingFeed:
    """The obstacle feed as the bridge's process sees it (the interface Ros2Bridge uses:
    `prefix`, `handle`, `stats_dict`, `accept_age_s`)."""

    def __init__(self, prefix: str, checks: FeedChecks, wall_clock: Callable[[], float] = time.time,
                 depth: int = DEPTH) -> None:
        self.prefix, self.checks, self._wall = prefix, checks, wall_clock
        self._cond = threading.Condition()
        self._pending: dict[str, deque[Detection | TrackEstimate]] = {}
        self._depth = depth
        self._closed = False
        self.forwarded = self.overflow = 0
        self.rejected: Counter[str] = Counter()
        self._feed: dict[str, Any] = {"received": 0, "accepted": 0, "rejected": {}}
        self._age: tuple[float | None, float] = (None, time.monotonic())

    def handle(self, key: str, payload: bytes) -> bool:
        """The feed's checks; what passes waits for the daemon (True), at most `depth` per key
        (an older one pushed out: counted in `overflow`)."""
        d = self.checks.check(key, payload, self._wall(), self._reject)
        if d is None:
            return False
        with self._cond:
            q = self._pending.get(key)
            if q is None:
                q = self._pending[key] = deque(maxlen=self._depth)
            self.overflow += len(q) == self._depth
            q.append(d)
            self._cond.notify()
        return True

    def _reject(self, cause: str, detail: str) -> None:
        with self._cond:
            self.rejected[cause] += 1

    def take(self, most: int, timeout_s: float) -> list[Detection | TrackEstimate]:
        """Up to `most` waiting ones, the keys in turn, each key's oldest first; [] after the
        timeout or once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or bool(self._pending), timeout_s)
            batch: list[Detection | TrackEstimate] = []
            while self._pending and len(batch) < most:
                for key in list(self._pending):
                    q = self._pending[key]
                    batch.append(q.popleft())
                    if not q:
                        del self._pending[key]
                    if len(batch) == most:
                        break
            self.forwarded += len(batch)
        return batch

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def update(self, feed_stats: dict[str, Any], accept_age_s: float | None) -> None:
        """The daemon's feed figures, as it sent them."""
        with self._cond:
            self._feed, self._age = feed_stats, (accept_age_s, time.monotonic())

    def stats_dict(self) -> dict[str, Any]:
        with self._cond:
            return dict(self._feed)

    def accept_age_s(self, now_mono: float) -> float | None:
        with self._cond:
            age, at = self._age
        return None if age is None else age + (now_mono - at)

    def counts(self) -> dict[str, Any]:
        with self._cond:
            return {"forwarded": self.forwarded, "overflow": self.overflow, "checks_rejected": dict(self.rejected),
                    "pending": sum(len(q) for q in self._pending.values())}


class _Pose:
    """The vehicle's state as the daemon last sent it, aged since."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._st: tuple[VehicleState | None, float, float] = (None, float("inf"), time.monotonic())

    def set(self, st: VehicleState | None, age_s: float) -> None:
        with self._lock:
            self._st = (st, age_s, time.monotonic())

    def __call__(self) -> tuple[VehicleState | None, float]:
        with self._lock:
            st, age, at = self._st
        return st, age + (time.monotonic() - at)


def child_main(conn: Connection, cfg: Ros2Config, prefix: str, checks: FeedChecks, hardware_id: str,
               nice: int = NICE) -> None:
    """The bridge's process: open, then serve the daemon's messages until it says close (or is gone)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    with contextlib.suppress(OSError):
        os.nice(nice)
    feed, pose = ForwardingFeed(prefix, checks), _Pose()
    bridge = Ros2Bridge(cfg, feed, vehicle_state=pose, hardware_id=hardware_id)
    try:
        bridge.open(publish_thread=False)
    except Exception as e:  # no router, a bad config file: the daemon says it and exits 2
        conn.send(("error", str(e)))
        return
    lock, credit, stop = threading.Lock(), threading.Event(), threading.Event()
    credit.set()

    def send(msg: tuple[Any, ...]) -> None:
        with lock:
            conn.send(msg)

    def forward() -> None:  # one batch in flight: the next once the daemon has applied this one
        while not stop.is_set():
            if credit.wait(0.2) and (batch := feed.take(BATCH, 0.2)):
                credit.clear()
                send(("det", batch))

    send(("ready", bridge.inputs))
    worker = threading.Thread(target=forward, name="ros2-forward", daemon=True)
    worker.start()
    try:
        while (msg := conn.recv())[0] != "close":
            if msg[0] == "ack":
                credit.set()
            elif msg[0] == "out":
                _, latest, st, age, feed_stats, accept_age = msg
                for what, payload in latest.items():
                    bridge.offer(what, payload)
                pose.set(st, age)
                feed.update(feed_stats, accept_age)
                try:
                    bridge.publish_once(time.time())
                except Exception as e:  # never let one bad output stop the others
                    bridge._count_out_failure(e)
                send(("stats", {**bridge.stats_dict(), **feed.counts()}))
    except (EOFError, OSError):  # the daemon is gone: close the node (its tokens) and end
        pass
    finally:
        stop.set()
        feed.close()
        worker.join(2.0)
        bridge.close()
        with contextlib.suppress(OSError, ValueError):
            send(("closed", {**bridge.stats_dict(), **feed.counts()}))


class Ros2Process:
    """The daemon's side: Ros2Bridge's interface (`open`, `offer`, `stats_dict`, `close`)."""

    def __init__(self, cfg: Ros2Config, feed: Any, *, vehicle_state: Callable[[], tuple[VehicleState | None, float]]
                 | None = None, gate: Any = None, emit: Callable[[Event], None] | None = None,
                 wall_clock: Callable[[], float] = time.time, hardware_id: str = "") -> None:
        self.cfg, self.feed, self.vehicle_state, self.gate, self.emit = cfg, feed, vehicle_state, gate, emit
        self.wall, self.hardware_id = wall_clock, hardware_id
        self._latest: dict[str, bytes] = {}
        self._send_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._child: dict[str, Any] = {}
        self.accepted = self.late = 0        # what the tracker took of what the child forwarded
        self._closing, self._closed = threading.Event(), threading.Event()
        self._threads: list[threading.Thread] = []
        self._conn: Connection | None = None
        self.proc: Any = None
        self.inputs = "nothing"

    def open(self) -> None:
        ctx = mp.get_context("spawn")   # a fresh interpreter: nothing of the daemon's threads or sessions
        self._conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(target=child_main, name="smpc-ros2", daemon=True,
                                args=(child_conn, self.cfg, self.feed.prefix, self.feed.checks, self.hardware_id))
        self.proc.start()
        child_conn.close()
        msg = self._first_message()
        if msg[0] == "error":
            self.proc.join(5.0)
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
        except EOFError:
            self.proc.join(5.0)
            raise ConnectionError(f"ros2: the bridge's process ended at start (exit {self.proc.exitcode})") from None
        self.proc.kill()
        raise ConnectionError(f"ros2: the bridge's process did not start within {wait_s:g} s")

    def offer(self, what: str, payload: bytes) -> None:
        """As Ros2Bridge.offer: kept (on the control loop's thread), sent at publish_hz."""
        self._latest[what] = payload

    def _send(self, msg: tuple[Any, ...]) -> None:
        assert self._conn is not None
        with self._send_lock:
            self._conn.send(msg)

    def _receive(self) -> None:
        """Batches into the tracker between ticks; the child's counts."""
        assert self._conn is not None
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "det":
                if self.gate is not None:
                    self.gate.wait_idle()
                took = sum(self.feed.add_checked(d) for d in msg[1])
                with self._stats_lock:
                    self.accepted += took
                    self.late += len(msg[1]) - took
                with contextlib.suppress(OSError):
                    self._send(("ack",))
            else:   # "stats", "closed"
                with self._stats_lock:
                    self._child = msg[1]
                if msg[0] == "closed":
                    self._closed.set()
                    return
        self._closed.set()
        if not self._closing.is_set():
            self.proc.join(2.0)
            if self.emit is not None:
                self.emit(ROS2_LOST(self.wall(), exit_code=self.proc.exitcode))

    def _send_outputs(self) -> None:
        period = 1.0 / self.cfg.publish_hz
        next_t = time.monotonic()
        while not self._closing.is_set():
            next_t += period
            if self.gate is not None:
                self.gate.wait_idle()
            st, age = self.vehicle_state() if self.vehicle_state is not None else (None, float("inf"))
            try:
                self._send(("out", dict(self._latest), st, age, self.feed.stats_dict(),
                            self.feed.accept_age_s(time.monotonic())))
            except OSError:   # the child is gone (_receive says so)
                return
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            elif self._closing.wait(delay):
                return

    def close(self) -> None:
        self._closing.set()
        with contextlib.suppress(OSError, ValueError):
            self._send(("close",))
        self._closed.wait(10.0)
        for th in self._threads:
            th.join(2.0)
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        if self._conn is not None:
            self._conn.close()
        if self.emit is not None:
            self.emit(ROS2_SUMMARY(self.wall(), **self.stats_dict()))

    def stats_dict(self) -> dict[str, Any]:
        """The child's counts, with what the tracker took of them (`accepted`, `late`)."""
        with self._stats_lock:
            d = {"received": 0, "rejected_messages": 0, "rejected": {}, "detections": 0, "empty": 0, "shed": 0,
                 "published": 0, "forwarded": 0, "overflow": 0, "pending": 0, "checks_rejected": {}, **self._child}
            d.update(accepted=self.accepted, late=self.late)
        return d
