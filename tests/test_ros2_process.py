"""The ROS 2 bridge in its own process (io/ros2/process.py, io/ros2/child.py).

- ForwardingFeed (logic): the feed's own checks refuse by cause; what passes waits, at most
  `depth` per key (an older one pushed out, counted); batches take the keys in turn.
- On a real graph (a router child, the bridge's child process, a client publishing and
  observing): detections reach the daemon's tracker, implausible ones are refused in the
  child without reaching it, the plan goes out as a Path at >= 9 Hz, the node's tokens are
  there while it runs and gone after close; killed mid-run, the child is reported lost once
  and nothing raises; stopped (SIGSTOP), it cannot hold up the daemon's close: killed.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import Detection, VehiclePlan, VehicleState
from smpc_offboard.core import compiled
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.ros2 import graph
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.child import ForwardingFeed
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.ros2.process import Ros2Process
from smpc_offboard.io.ros2.schema import Schema
from smpc_offboard.io.zenoh_feed import FeedChecks, ObstacleFeed, make_config
from tools.procs import wait_until
from tools.ros2_publisher import ArrayWriter

BOX = ((-60.0, -60.0, 0.0), (60.0, 60.0, 30.0))


def _det(oid: str, x: float, stamp: float) -> bytes:
    return wire.encode_detection(Detection(oid, stamp, np.array([x, 0.0]), 1.0, np.eye(2) * 0.1))


def test_forwarding_feed_checks_coalesces_and_batches() -> None:
    now = time.time()
    f = ForwardingFeed("smpc", FeedChecks(box=BOX), wall_clock=lambda: now, depth=2)
    for x in (1.0, 2.0, 3.0):   # the third pushes the first out
        assert f.handle("smpc/obstacles/a/detection", _det("a", x, now))
    assert f.handle("smpc/obstacles/b/detection", _det("b", 10.0, now))
    assert not f.handle("smpc/obstacles/c/detection", _det("c", 500.0, now))  # outside the world
    assert not f.handle("smpc/obstacles/x/detection", _det("d", 4.0, now))    # the key's id is another
    assert not f.handle("smpc/obstacles/e/detection", b"{not json")
    assert sum(f.rejected.values()) == 3 and f.rejected["id"] == 1
    assert f.counts()["pending"] == 3
    batch = f.take(2, 0.0) + f.take(5, 0.0)    # the obstacles in turn, each one's oldest first
    assert [(d.obstacle_id, float(d.position_enu_m[0])) for d in batch] == [("a", 2.0), ("b", 10.0), ("a", 3.0)]
    assert f.take(5, 0.0) == []
    few = ForwardingFeed("smpc", FeedChecks(box=BOX), wall_clock=lambda: now, max_keys=2)
    assert [few.handle(f"smpc/obstacles/{i}/detection", _det(i, 1.0, now)) for i in "abc"] == [True, True, False]
    assert few.counts()["overflow"] == 1                                        # a third obstacle refused
    assert f.counts() == {"forwarded": 3, "overflow": 1, "checks_rejected": dict(f.rejected), "pending": 0}
    f.update({"received": 7, "accepted": 5, "rejected": {}}, 0.5, time.monotonic())
    age = f.accept_age_s(time.monotonic())
    assert age is not None and 0.5 <= age < 1.5 and f.stats_dict()["accepted"] == 5


def _signatures() -> dict[str, int]:
    """How many specializations each compiled kernel has: one more is a compile at run time."""
    from numba.core.registry import CPUDispatcher

    from smpc_offboard.core.control import reference_kernel, rows_kernel
    from smpc_offboard.core.qp import kernels as qp_kernels
    from smpc_offboard.core.tracking import kernels as tracker_kernels
    mods = (reference_kernel, rows_kernel, qp_kernels, tracker_kernels)
    out = {f"{m.__name__}.{k}": len(v.signatures) for m in mods for k, v in vars(m).items()
           if isinstance(v, CPUDispatcher)}
    assert len(out) >= 12, out   # the kernels are there to count (not numba switched off)
    return out


def _tokens(s: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]


@pytest.mark.loopback
def test_the_bridge_process_on_the_graph(router: str) -> None:
    compiled.warm_up()   # as the daemon does before its feeds open (the tracker's kernels)
    compiled_before = _signatures()
    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]  # no session
    writable: list[str] = []   # what reached the tracker with an array one could write to
    add_checked = feed.add_checked

    def watched(d: Any) -> bool:
        writable.extend(k for k, a in vars(d).items() if isinstance(a, np.ndarray) and a.flags.writeable)
        return add_checked(d)

    feed.add_checked = watched  # type: ignore[method-assign]
    st = VehicleState(time.time(), [1.0, 2.0, 10.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    events: list[Event] = []
    bridge = Ros2Process(Ros2Config(enabled=True, router=router, footprint="inscribed", queue_depth=100), feed,
                         vehicle_state=lambda: (st, 0.01), emit=events.append)
    bridge.open()
    sch = Schema("jazzy")
    obs = zenoh.open(make_config("client", connect=[router], connect_timeout_s=10.0))
    try:
        assert bridge.proc.pid != os.getpid() and bridge.proc.is_alive()
        wait_until(lambda: any(t.endswith("/NN/%/%/smpc_offboard") for t in _tokens(obs)), 10.0, "the node's token")
        det, path = sch.types[sm.DETECTION3D_ARRAY], sch.types[sm.PATH]
        got: list[float] = []
        sub = obs.declare_subscriber(graph.data_key(0, "/smpc/path", path.dds_name, path.type_hash),
                                     lambda s: got.append(time.monotonic()))
        pub = obs.declare_publisher(graph.data_key(0, "/detections", det.dds_name, det.type_hash),
                                    congestion_control=zenoh.CongestionControl.BLOCK)   # none lost on the way
        w = ArrayWriter(sch, "map", (0.0, 0.0, 0.0), 0.0, 20.0)
        now = time.time()
        far = [(f"far{i}", now, np.array([900.0, 900.0]), 1.0, None) for i in range(10)]
        for i in range(50):   # implausible arrays: refused in the child, none reaches the tracker
            pub.put(sch.serialize(w.message(now, far), sm.DETECTION3D_ARRAY),
                    attachment=graph.encode_attachment(i + 1, int(now * 1e9), bytes(16)))
        for k in range(5):   # two obstacles, five times: each track born, then updated (the kernels run)
            t = now + 0.1 * k
            pub.put(sch.serialize(w.message(t, [("o1", t, np.array([5.0, 5.0]), 2.0, np.eye(2) * 0.1),
                                                ("o2", t, np.array([-5.0, 5.0]), 3.0, None)]), sm.DETECTION3D_ARRAY),
                    attachment=graph.encode_attachment(51 + k, int(t * 1e9), bytes(16)))
        wait_until(lambda: bridge.stats_dict()["accepted"] == 10, 20.0, "every detection in the daemon's tracker")
        assert feed.track_count() == 2
        # what came through the pipe has the warmed types (read-only arrays): no compile on the
        # receive thread, which on a cold cache stalled it for seconds (CI, docs/ros2.md)
        assert _signatures() == compiled_before and writable == []
        plan = np.column_stack([np.arange(31.0), np.zeros(31), np.full(31, 10.0)])
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:   # the daemon's loop offering its plans
            bridge.offer("plan", wire.encode_plan(VehiclePlan("1", time.time(), 0.1 * np.arange(31), plan,
                                                            np.tile(0.01 * np.eye(2), (31, 1, 1)), 0.5)))
            time.sleep(0.05)
        sub.undeclare()
        assert len(got) >= 20 and (len(got) - 1) / (got[-1] - got[0]) >= 9.0, len(got)
        wait_until(lambda: bridge.stats_dict()["received"] == 55, 10.0, "the child's counts sent back")
        s = bridge.stats_dict()
        assert (s["accepted"], s["forwarded"], s["late"], s["detections"]) == (10, 10, 0, 510), s
        assert s["checks_rejected"] == {"implausible": 500} and feed.stats.received == 10, s
        bridge._send(("out", "not what the child can use"))   # one bad message: counted, the child serves on
        wait_until(lambda: bridge.stats_dict()["child_failures"] == {"ValueError": 1}, 10.0, "the child's count")
        assert bridge.proc.is_alive()
    finally:
        bridge.close()
    assert bridge.proc.exitcode == 0
    wait_until(lambda: not [t for t in _tokens(obs) if "smpc_offboard" in t], 10.0, "the node's tokens gone")
    obs.close()
    assert [e.kind for e in events] == ["ros2_ready", "ros2_summary"]


@pytest.mark.loopback
def test_a_dead_bridge_process_is_reported_once(router: str) -> None:
    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]
    events: list[Event] = []
    bridge = Ros2Process(Ros2Config(enabled=True, router=router), feed, emit=events.append)
    bridge.open()
    os.kill(bridge.proc.pid, signal.SIGKILL)
    wait_until(lambda: any(e.kind == "ros2_lost" for e in events), 10.0, "the loss said")
    bridge.offer("state", b"{}")   # the daemon goes on offering: nothing raises
    bridge.close()
    lost: list[dict[str, Any]] = [dict(e.fields) for e in events if e.kind == "ros2_lost"]
    assert lost == [{"exit_code": -signal.SIGKILL}]


@pytest.mark.loopback
def test_a_stopped_bridge_process_cannot_hold_up_the_close(router: str) -> None:
    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]
    bridge = Ros2Process(Ros2Config(enabled=True, router=router), feed)
    bridge.open()
    wait_until(lambda: bridge.stats_dict()["published"] > 0, 10.0, "the child publishing")
    os.kill(bridge.proc.pid, signal.SIGSTOP)
    for _ in range(200):   # the daemon goes on offering while the child does not read
        bridge.offer("plan", b"x" * 4096)
    wait_until(lambda: bridge.stats_dict()["skipped_outputs"] >= 3, 10.0, "output periods skipped, not queued")
    closer = threading.Thread(target=bridge.close)
    closer.start()
    closer.join(60.0)
    assert not closer.is_alive(), "close() hung on a stopped child"
    assert bridge.proc.exitcode == -signal.SIGKILL


@pytest.mark.loopback
def test_sigterm_closes_the_bridge_process_cleanly(router: str) -> None:
    """systemd stops every process of the service: the child closes its node and says so (a
    warning, not the error of a loss)."""
    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]
    events: list[Event] = []
    bridge = Ros2Process(Ros2Config(enabled=True, router=router), feed, emit=events.append)
    bridge.open()
    obs = zenoh.open(make_config("client", connect=[router], connect_timeout_s=10.0))
    try:
        wait_until(lambda: any("smpc_offboard" in t for t in _tokens(obs)), 10.0, "the node's token")
        os.kill(bridge.proc.pid, signal.SIGTERM)
        wait_until(lambda: bridge.proc.exitcode is not None, 10.0, "the child ended")
        assert bridge.proc.exitcode == 0
        wait_until(lambda: not any("smpc_offboard" in t for t in _tokens(obs)), 10.0, "its tokens undeclared")
        bridge.close()
    finally:
        obs.close()
    assert [e.kind for e in events] == ["ros2_ready", "ros2_closed", "ros2_summary"]   # closed, not lost


def test_a_message_the_daemon_cannot_read_still_returns_the_credit() -> None:
    """A batch that fails to unpickle is counted, and the child is told to send the next: it
    sends one batch at a time, and would wait for ever (a fake pipe: the logic alone)."""
    class Pipe:
        def __init__(self) -> None:
            self.sent: list[tuple[Any, ...]] = []
            self.script: list[BaseException] = [ValueError("a batch that does not unpickle"), EOFError()]

        def recv(self) -> Any:
            raise self.script.pop(0)

        def send(self, msg: tuple[Any, ...]) -> None:
            self.sent.append(msg)

    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]
    bridge = Ros2Process(Ros2Config(enabled=True), feed)
    pipe = Pipe()
    bridge._conn = pipe  # type: ignore[assignment]
    bridge._receive()
    assert pipe.sent == [("ack",)] and bridge.failures == {"receive": 1} and bridge._closed.is_set()
