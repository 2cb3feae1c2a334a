"""The ROS 2 bridge's own process: `child_main`, started by `process.Ros2Process`.

It runs `Ros2Bridge` whole (the node, the fair inbox, the codec) with a `ForwardingFeed` in
place of the obstacle feed: the feed's own checks (`FeedChecks`, the same code the native
feed runs) refuse here, counted by cause and logged once each; what passes waits, at most
`DEPTH` per obstacle key and `MAX_KEYS` keys (beyond: pushed out or refused, counted in
`overflow`), until the daemon takes a batch, the keys in turn. One batch is in flight: the
next goes once the daemon has applied this one, so a flood backs up here, never in the
daemon. Each "out" message from the daemon (its latest state, plan and tracks, the vehicle's
pose, the feed's figures, stamped with the daemon's monotonic clock, which is the machine's)
is published at once, and answered with the bridge's counts.

Signals: Ctrl-C reaches the whole process group, and the daemon's shutdown closes the bridge
itself, so SIGINT is ignored here; SIGTERM (systemd stops every process of the service)
closes the node cleanly, as "close" does.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from multiprocessing.connection import Connection
from types import FrameType
from typing import Any

from smpc_offboard.contracts.types import Detection, TrackEstimate, VehicleState
from smpc_offboard.io.ros2.bridge import Ros2Bridge
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.zenoh_feed import FeedChecks

log = logging.getLogger(__name__)

BATCH = 64        # the most detections the daemon takes at once
DEPTH = 32        # detections of one obstacle waiting for the daemon at most (a flood's older ones go):
#                   seconds of a detector's rate, for a daemon kept from them on a busy machine
MAX_KEYS = 256    # obstacles with detections waiting at most (a flood of new ids is refused beyond)


class ForwardingFeed:
    """The obstacle feed as the bridge's process sees it (the interface Ros2Bridge uses:
    `prefix`, `handle`, `stats_dict`, `accept_age_s`)."""

    def __init__(self, prefix: str, checks: FeedChecks, wall_clock: Callable[[], float] = time.time,
                 depth: int = DEPTH, max_keys: int = MAX_KEYS) -> None:
        self.prefix, self.checks, self._wall = prefix, checks, wall_clock
        self._cond = threading.Condition()
        self._pending: OrderedDict[str, deque[Detection | TrackEstimate]] = OrderedDict()
        self._depth, self._max_keys = depth, max_keys
        self._closed = False
        self.forwarded = self.overflow = 0
        self.rejected: Counter[str] = Counter()
        self._feed: dict[str, Any] = {"received": 0, "accepted": 0, "rejected": {}}
        self._age: tuple[float | None, float] = (None, time.monotonic())

    def handle(self, key: str, payload: bytes) -> bool:
        """The feed's checks; what passes waits for the daemon (True)."""
        d = self.checks.check(key, payload, self._wall(), self._reject)
        if d is None:
            return False
        with self._cond:
            q = self._pending.get(key)
            if q is None:
                if len(self._pending) >= self._max_keys:
                    self.overflow += 1
                    return False
                q = self._pending[key] = deque(maxlen=self._depth)
            self.overflow += len(q) == self._depth
            q.append(d)
            self._cond.notify()
        return True

    def _reject(self, cause: str, detail: str) -> None:
        with self._cond:
            first = cause not in self.rejected
            self.rejected[cause] += 1
        if first:
            log.warning("ros2: refused by the feed's checks (%s): %s (further ones counted, not logged)", cause,
                        detail[:160])

    def take(self, most: int, timeout_s: float) -> list[Detection | TrackEstimate]:
        """Up to `most` waiting ones, one per key in turn (each key's oldest first); [] after
        the timeout or once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or bool(self._pending), timeout_s)
            batch: list[Detection | TrackEstimate] = []
            while self._pending and len(batch) < most:
                key, q = next(iter(self._pending.items()))
                batch.append(q.popleft())
                if q:
                    self._pending.move_to_end(key)   # served: last in turn
                else:
                    del self._pending[key]
            self.forwarded += len(batch)
        return batch

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def update(self, feed_stats: dict[str, Any], accept_age_s: float | None, at_mono: float) -> None:
        """The daemon's feed figures, as of its (the machine's) monotonic time at_mono."""
        with self._cond:
            self._feed, self._age = feed_stats, (accept_age_s, at_mono)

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
    """The vehicle's state as the daemon last sent it, aged since (monotonic: the machine's)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._st: tuple[VehicleState | None, float, float] = (None, float("inf"), time.monotonic())

    def set(self, st: VehicleState | None, age_s: float, at_mono: float) -> None:
        with self._lock:
            self._st = (st, age_s, at_mono)

    def __call__(self) -> tuple[VehicleState | None, float]:
        with self._lock:
            st, age, at = self._st
        return st, age + (time.monotonic() - at)


class _Terminated(BaseException):   # not an Exception: no generic handler may swallow it
    """SIGTERM: close as "close" does."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _Terminated()


def child_main(conn: Connection, cfg: Ros2Config, prefix: str, checks: FeedChecks, hardware_id: str) -> None:
    """The bridge's process: open, then serve the daemon's messages until it says close, is
    gone, or SIGTERM comes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s smpc-offboard ros2-bridge %(levelname)s %(message)s")
    # the daemon's priority, not below it: the tick is first already by the loop thread's own
    # claim (SCHED_FIFO, or nice -10), and a bridge below it gains the tick nothing
    feed, pose = ForwardingFeed(prefix, checks), _Pose()
    try:
        bridge = Ros2Bridge(cfg, feed, vehicle_state=pose, hardware_id=hardware_id)
        bridge.open(publish_thread=False)
    except _Terminated:
        return
    except Exception as e:  # no router, a bad config file: the daemon says it and exits 2
        with contextlib.suppress(OSError):
            conn.send(("error", str(e)))
        return
    _serve(conn, bridge, feed, pose)


def _publish(msg: tuple[Any, ...], bridge: Ros2Bridge, feed: ForwardingFeed, pose: _Pose) -> None:
    """The daemon's "out": what to publish, its state and its feed's counts; published now."""
    _, latest, st, age, feed_stats, accept_age, at_mono = msg
    for what, payload in latest.items():
        bridge.offer(what, payload)
    pose.set(st, age, at_mono)
    feed.update(feed_stats, accept_age, at_mono)
    bridge.publish_safely(time.time())


def _serve(conn: Connection, bridge: Ros2Bridge, feed: ForwardingFeed, pose: _Pose) -> None:
    lock, credit, stop = threading.Lock(), threading.Event(), threading.Event()
    credit.set()

    def send(msg: tuple[Any, ...]) -> None:
        with lock:
            conn.send(msg)

    def forward() -> None:  # one batch in flight: the next once the daemon has applied this one
        while not stop.is_set():
            if credit.wait(0.2) and (batch := feed.take(BATCH, 0.2)):
                credit.clear()
                try:
                    send(("det", batch))
                except OSError:   # the daemon is gone: the main loop ends on its EOF
                    return

    worker = threading.Thread(target=forward, name="ros2-forward", daemon=True)
    failed: Counter[str] = Counter()   # messages from the daemon we could not take (unpickled, or used)
    try:
        send(("ready", bridge.inputs))
        worker.start()
        while True:
            try:
                msg = conn.recv()
                if msg[0] == "close":
                    break
                if msg[0] == "ack":
                    credit.set()
                elif msg[0] == "out":
                    _publish(msg, bridge, feed, pose)
                    send(("stats", {**bridge.stats_dict(), **feed.counts(), "child_failures": dict(failed)}))
            except (EOFError, OSError, _Terminated):  # the daemon is gone, or systemd stops us: close the node
                break
            except Exception as e:  # one bad message must not end the bridge: counted, the stream read on
                if not failed:
                    log.warning("ros2 bridge: a message from the daemon failed: %s: %s (further ones counted)",
                                type(e).__name__, e)
                failed[type(e).__name__] += 1
    except (EOFError, OSError, _Terminated):  # the daemon is gone, or systemd stops us: close the node
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # closing already
        stop.set()
        feed.close()
        if worker.is_alive():
            worker.join(2.0)
        bridge.close()
        with contextlib.suppress(OSError, ValueError):
            send(("closed", {**bridge.stats_dict(), **feed.counts(), "child_failures": dict(failed)}))
