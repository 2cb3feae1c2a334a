"""The daemon on a ROS 2 graph (rmw_zenoh): ROS 2 detections in, its plan, pose, tracks and
status out. Runs in the bridge's own process (`ros2.isolation = "process"`, the default:
child.py, process.py), or on threads of the daemon's (`"thread"`).

In: Zenoh's callback files each message under its publisher (inbox.py: publishers served in
turn, so a flooding one cannot starve the others); the bridge's worker decodes each
Detection3DArray (and each configured PoseWithCovarianceStamped) into the project's Detections
in the world frame (codec.py), and each of those goes to `feed.handle` as a native detection
does: in the daemon's process the obstacle feed itself (the wire's checks, the plausibility
rules, the tracker, the counts by cause); in the bridge's process the same checks, then on to
the daemon (child.ForwardingFeed). What the codec refuses is counted here by cause; nothing
raises into Zenoh.
Out: the daemon's native outputs (state, plan, tracks: the JSON the control loop publishes)
are offered here as they go out (`offer`, a dict store); `publish_safely` turns the latest
into ROS 2 messages, with the vehicle's attitude (`vehicle_state`): on the bridge's own
thread at `publish_hz` (waiting like the feed while a control tick runs), or when the daemon's
side of the bridge's process sends them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.events import Event, kind
from smpc_offboard.contracts.types import Detection, VehiclePlan, VehicleState
from smpc_offboard.io.ros2 import codec, graph
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.ros2.inbox import FairInbox
from smpc_offboard.io.ros2.node import Publisher, Ros2Node
from smpc_offboard.io.ros2.schema import Schema

log = logging.getLogger(__name__)

ROS2_READY = kind("ros2_ready", "on the ROS 2 graph: node {node} (domain {domain_id}, {distribution}) via "
                  "{router}; detections from {inputs}")
ROS2_SUMMARY = kind("ros2_summary", "ROS 2: {received} messages in ({rejected_messages} refused, {shed} shed), "
                    "{detections} detections to the feed ({accepted} accepted); {published} messages out")
PLAN_STALE_S = 1.0   # a plan older than this is no longer published (the daemon stopped planning)


def ready_event(cfg: Ros2Config, t: float, inputs: str) -> Event:
    return ROS2_READY(t, node=f"{cfg.namespace.rstrip('/')}/{cfg.node_name}", domain_id=cfg.domain_id,
                      distribution=cfg.distribution, router=cfg.config_file or cfg.router, inputs=inputs)


def every(period_s: float, stop: threading.Event, gate: Any, body: Callable[[], bool]) -> None:
    """`body` every period_s (after any running tick: `gate`) until `stop` is set or it
    returns False; a late one starts the next period from now rather than catching up."""
    next_t = time.monotonic()
    while not stop.is_set():
        next_t += period_s
        if gate is not None:
            gate.wait_idle()
        if not body():
            return
        delay = next_t - time.monotonic()
        if delay < 0:
            next_t = time.monotonic()
        elif stop.wait(delay):
            return


@dataclass
class BridgeStats:
    received: int = 0                 # messages on the input topics
    rejected_messages: int = 0        # messages of which nothing reached the tracker
    rejected: Counter[str] = field(default_factory=Counter)   # by cause: the codec's, "type", "feed"
    detections: int = 0               # decoded detections handed to the feed
    accepted: int = 0                 # ... and taken by it
    empty: int = 0                    # well-formed messages with no detection
    shed: int = 0                     # pushed out of a publisher's queue before decoding
    published: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "rejected_messages": self.rejected_messages,
                "rejected": dict(self.rejected), "detections": self.detections, "accepted": self.accepted,
                "empty": self.empty, "shed": self.shed, "published": dict(self.published)}


class Ros2Bridge:
    """One bridge per daemon run: `open()` after the obstacle feed exists, `offer()` from the
    daemon's publish path, `close()` at shutdown."""

    def __init__(self, cfg: Ros2Config, feed: Any, *, vehicle_state: Callable[[], tuple[VehicleState | None, float]]
                 | None = None, gate: Any = None, emit: Callable[[Event], None] | None = None,
                 wall_clock: Callable[[], float] = time.time, hardware_id: str = "") -> None:
        self.cfg, self.feed = cfg, feed
        self.schema = Schema(cfg.distribution)
        self.frames = codec.FrameMap(cfg.world_frame, cfg.frames)
        self.node = Ros2Node(cfg, self.schema)
        self.vehicle_state, self.gate, self.emit = vehicle_state, gate, emit
        self.wall = wall_clock
        self.hardware_id = hardware_id
        self.stats = BridgeStats()
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self._pubs: dict[str, Publisher] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._worker: threading.Thread | None = None
        self.inbox: FairInbox[tuple[Callable[[bytes], int], bytes]] = FairInbox(cfg.queue_depth)
        self._logged: set[str] = set()
        self.inputs = "nothing"

    # --- lifecycle ---------------------------------------------------------------------------
    def open(self, publish_thread: bool = True) -> None:
        """Connect, declare the endpoints, start the input worker and (unless the caller drives
        `publish_safely` itself, as the bridge's process does) the output thread."""
        cfg = self.cfg
        self.node.open()
        inputs = []
        if cfg.detections_topic:
            self._subscribe(cfg.detections_topic, sm.DETECTION3D_ARRAY, self.handle_detections)
            inputs.append(self.node.topic(cfg.detections_topic))
        for p in cfg.pose_inputs:
            self._subscribe(p.topic, sm.POSE_COV_STAMPED, self._pose_handler(p.obstacle_id, p.radius_m))
            inputs.append(self.node.topic(p.topic))
        for topic, ros_type in ((cfg.path_topic, sm.PATH), (cfg.pose_topic, sm.POSE_STAMPED),
                                (cfg.tracks_topic, sm.DETECTION3D_ARRAY), (cfg.markers_topic, sm.MARKER_ARRAY),
                                (cfg.status_topic, sm.DIAGNOSTIC_ARRAY)):
            if topic:
                self._pubs[topic] = self.node.publisher(topic, ros_type)
        if publish_thread:
            self._thread = threading.Thread(target=self._run, name="ros2-pub", daemon=True)
            self._thread.start()
        self._worker = threading.Thread(target=self._work, name="ros2-in", daemon=True)
        self._worker.start()
        self.inputs = ", ".join(inputs) or "nothing"
        if self.emit is not None:
            self.emit(ready_event(cfg, self.wall(), self.inputs))

    def close(self) -> None:
        self._stop.set()
        self.inbox.close()
        for th in (self._thread, self._worker):
            if th is not None:
                th.join(2.0)
        self.node.close()
        if self.emit is not None:
            self.emit(ROS2_SUMMARY(self.wall(), **self.stats_dict()))

    def stats_dict(self) -> dict[str, Any]:
        with self._lock:
            d = self.stats.as_dict()
        d["published"] = sum(d["published"].values())
        return d

    # --- in ----------------------------------------------------------------------------------
    def _subscribe(self, topic: str, ros_type: str, handle: Callable[[bytes], int]) -> None:
        t = self.schema.types[ros_type]

        def on_sample(sample: Any) -> None:   # on Zenoh's thread: file it, decode nothing
            try:
                parts = str(sample.key_expr).rsplit("/", 2)
                payload = sample.payload.to_bytes()
                raw = sample.attachment.to_bytes() if sample.attachment is not None else b""
            except Exception as e:  # a sample we cannot even read
                self._refuse("cdr", f"unreadable sample: {e}")
                return
            try:
                source = graph.decode_attachment(raw)[2]
            except ValueError:   # no rmw_zenoh attachment: served, with the other such, as one publisher
                source = b""
            if parts[-2:] != [t.dds_name, t.type_hash]:
                self._refuse("type", f"{parts[-2]}/{parts[-1][:20]} on {topic}, want {t.dds_name}/{t.type_hash[:20]}")
                return
            if not self.inbox.put(source, (handle, payload)):
                with self._lock:
                    self.stats.received += 1
                    self.stats.shed += 1

        self.node.subscribe(topic, ros_type, on_sample)

    def _work(self) -> None:
        """The inbox, publishers in turn, decoded and fed (waiting while a control tick runs)."""
        while not self._stop.is_set():
            item = self.inbox.get(0.2)
            if item is None:
                continue
            if self.gate is not None:
                self.gate.wait_idle()
            handle, payload = item
            try:
                handle(payload)
            except Exception as e:  # a bug must not stop the bridge's input: counted as the payload's
                self._refuse("cdr", f"{type(e).__name__}: {e}")

    def handle_detections(self, payload: bytes) -> int:
        """One Detection3DArray (also the entry point of tests and the benchmark): the number
        of its detections the feed took."""
        try:
            results = codec.detections_from_array(self.schema, payload, self.frames, self.cfg.footprint,
                                                  self.cfg.id_prefix)
        except codec.Rejected as r:
            self._refuse(r.cause, str(r))
            return 0
        return self._feed(results)

    def _pose_handler(self, obstacle_id: str, radius_m: float) -> Callable[[bytes], int]:
        return lambda payload: self.handle_pose(payload, obstacle_id, radius_m)

    def handle_pose(self, payload: bytes, obstacle_id: str, radius_m: float) -> int:
        try:
            results: list[Detection | codec.Rejected] = [
                codec.detection_from_pose(self.schema, payload, self.frames, obstacle_id, radius_m)]
        except codec.Rejected as r:
            results = [r]
        return self._feed(results)

    def _feed(self, results: list[Detection | codec.Rejected]) -> int:
        took = 0
        for r in results:
            if isinstance(r, codec.Rejected):
                self._count(r.cause, str(r))
                continue
            # the native detection's path, whole: the wire's decode and checks, plausibility, tracker
            ok = self.feed.handle(f"{self.feed.prefix}/obstacles/{r.obstacle_id}/detection", wire.encode_detection(r))
            took += ok
            with self._lock:
                self.stats.detections += 1
                self.stats.accepted += ok
            if not ok:
                self._count("feed", f"the feed refused {r.obstacle_id} (its stats say why)")
        with self._lock:
            self.stats.received += 1
            self.stats.empty += not results
            self.stats.rejected_messages += bool(results) and not took
        return took

    def _refuse(self, cause: str, detail: str) -> None:
        """A whole message refused before decoding its detections."""
        with self._lock:
            self.stats.received += 1
            self.stats.rejected_messages += 1
        self._count(cause, detail)

    def _count(self, cause: str, detail: str) -> None:
        with self._lock:
            self.stats.rejected[cause] += 1
            first = cause not in self._logged
            self._logged.add(cause)
        if first:
            log.warning("ros2: refused (%s): %s (further ones counted, not logged)", cause, detail[:160])

    # --- out ---------------------------------------------------------------------------------
    def offer(self, what: str, payload: bytes) -> None:
        """The daemon's native output `what` (state, plan, tracks) as it goes out: kept, not
        decoded (this runs on the control loop's thread)."""
        self._latest[what] = payload

    def _run(self) -> None:
        every(1.0 / self.cfg.publish_hz, self._stop, self.gate, lambda: self.publish_safely(self.wall()))

    def publish_safely(self, t: float) -> bool:
        """`publish_once`, a failure counted (and logged once) rather than raised: True."""
        try:
            self.publish_once(t)
        except Exception as e:  # never let one bad output stop the others
            self._count_out_failure(e)
        return True

    def _count_out_failure(self, e: Exception) -> None:
        with self._lock:
            self.stats.published["failed"] += 1
            first = "out" not in self._logged
            self._logged.add("out")
        if first:
            log.warning("ros2: publishing failed: %s: %s (further ones counted)", type(e).__name__, e)

    def _put(self, topic: str, msg: Any, ros_type: str, t: float) -> None:
        pub = self._pubs.get(topic)
        if pub is None:
            return
        pub.put(self.schema.serialize(msg, ros_type), t)
        with self._lock:
            self.stats.published[ros_type] += 1

    def publish_once(self, t: float) -> None:
        """Every output from the latest of what the daemon offered (one tick of the thread)."""
        cfg, frame, sch = self.cfg, self.cfg.world_frame, self.schema
        latest = dict(self._latest)
        plan = wire.decode_plan(latest["plan"]) if "plan" in latest else None
        if plan is not None and t - plan.stamp < PLAN_STALE_S:
            self._put(cfg.path_topic, codec.path_message(sch, plan.stamp, frame, plan.times_s, plan.positions_enu_m),
                      sm.PATH, t)
        st, age = self.vehicle_state() if self.vehicle_state is not None else (None, 0.0)
        if st is not None:
            self._put(cfg.pose_topic, codec.pose_message(sch, t - age, frame, st.pos_enu_m, st.q_enu_flu),
                      sm.POSE_STAMPED, t)
        tracks = _tracks(wire.decode_tracks(latest["tracks"])) if "tracks" in latest else []
        if "tracks" in latest:
            self._put(cfg.tracks_topic, codec.tracks_message(sch, t, frame, tracks, cfg.obstacle_height_m),
                      sm.DETECTION3D_ARRAY, t)
            self._put(cfg.markers_topic, codec.markers_message(sch, t, frame, tracks, cfg.obstacle_height_m),
                      sm.MARKER_ARRAY, t)
        level, text, values = self.status(t, latest, plan, len(tracks))
        self._put(cfg.status_topic, codec.diagnostics_message(sch, t, f"{cfg.node_name}: controller",
                                                              self.hardware_id, level, text, values),
                  sm.DIAGNOSTIC_ARRAY, t)

    def status(self, t: float, latest: dict[str, bytes], plan: VehiclePlan | None,
               n_tracks: int) -> tuple[str, str, dict[str, Any]]:
        """The status: ok while the daemon plans and the feed is fresh; warn without a plan or
        with a silent feed; stale before the daemon published anything."""
        state = wire.decode_vehicle_state(latest["state"]) if "state" in latest else None
        feed = self.feed.stats_dict()
        age = self.feed.accept_age_s(time.monotonic())
        values: dict[str, Any] = {
            "mode": state["mode"] if state else "", "armed": state["armed"] if state else "",
            "plan_age_s": round(t - plan.stamp, 3) if plan else "", "tracks": n_tracks,
            "feed_received": feed["received"], "feed_accepted": feed["accepted"],
            "feed_rejected": sum(feed["rejected"].values()), "feed_age_s": "" if age is None else round(age, 3),
            **{f"ros2_{k}": v for k, v in self.stats_dict().items() if k != "rejected"},
        }
        if state is None:
            return "stale", "no vehicle state yet", values
        if plan is None or t - plan.stamp >= PLAN_STALE_S:
            return "warn", "not planning", values
        if age is None or age > 1.0:
            return "warn", "planning; the obstacle feed is silent", values
        return "ok", "planning", values


def _tracks(obj: dict[str, Any]) -> list[codec.Track]:
    return [(t["id"], float(t["radius"]), np.asarray(t["mean"], float), np.asarray(t["covariance"], float))
            for t in obj["tracks"]]
