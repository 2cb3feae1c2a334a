"""The flight log: an MCAP file with JSON-encoded, versioned channels (Foxglove opens it).

Every tick (every `loop.log_every`-th) is recorded on /smpc/tick (schema smpc.log.tick/1):
time, phase, state, setpoint, plan, solve diagnostics, the first stage of each considered
obstacle's prediction with its clearance, the simulation's true obstacles when published.
Events (smpc_offboard.contracts.events: kind, t, severity, fields, text) go on /smpc/event.
Beside them, at `scene_hz`, the Foxglove well-known schemas of `viz.scene_messages`
(/scene, /vehicle/pose, /plots): opening the file in Foxglove shows the 3-D scene and the
plots without set-up. Written by a thread from a queue so the control loop never waits on
the disk.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

TICK_SCHEMA = "smpc.log.tick/1"
EVENT_SCHEMA = "smpc.log.event/1"
META_SCHEMA = "smpc.log.meta/1"
_SCHEMAS = {
    TICK_SCHEMA: {"type": "object", "properties": {"t": {"type": "number"}, "state": {"type": "object"},
                                                   "setpoint": {"type": "object"}, "plan": {"type": "array"},
                                                   "diag": {"type": "object"}, "tracks": {"type": "array"}}},
    EVENT_SCHEMA: {"type": "object", "properties": {"t": {"type": "number"}, "text": {"type": "string"}}},
    META_SCHEMA: {"type": "object"},
}
_TOPICS = {"/smpc/tick": TICK_SCHEMA, "/smpc/event": EVENT_SCHEMA, "/smpc/meta": META_SCHEMA}


class FlightLog:
    def __init__(self, path: Path, scene_hz: float = 10.0, gate: Any = None) -> None:
        self.gate = gate  # the control tick's priority (gate.TickGate): encode between ticks
        self.path = path
        self.scene_hz = scene_hz
        self.q: queue.Queue[tuple[str, float, dict[str, Any]] | None] = queue.Queue(maxsize=20000)
        self.dropped = 0
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
        self._thread.start()

    def write(self, topic: str, t_wall: float, record: dict[str, Any]) -> None:
        try:
            self.q.put_nowait((topic, t_wall, record))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        if self._thread is not None:
            self.q.put(None)
            self._thread.join(10.0)

    def _run(self) -> None:
        with self.path.open("wb") as fh:
            # small chunks, flushed as they close: a daemon killed mid-flight leaves a log that
            # reads up to its last second or so (read_log)
            w = Writer(fh, chunk_size=64 * 1024)
            w.start(profile="", library="smpc-offboard")
            chans = {}
            for topic, schema in _TOPICS.items():
                sid = w.register_schema(schema, "jsonschema", json.dumps(_SCHEMAS[schema]).encode())
                chans[topic] = w.register_channel(topic, "json", sid)
            scene = self.scene_hz > 0
            if scene:
                from smpc_offboard.io import viz

                for topic, (name, enc, data) in viz.schemas().items():
                    chans[topic] = w.register_channel(topic, "protobuf", w.register_schema(name, enc, data))
                chans[viz.PLOTS_TOPIC] = w.register_channel(viz.PLOTS_TOPIC, "json", 0)
            last_scene = -1e18
            while True:
                item = self.q.get()
                if item is None:
                    break
                if self.gate is not None:
                    self.gate.wait_idle()
                if self.q.empty():
                    fh.flush()  # nothing waiting: what is written reaches the disk
                topic, t, rec = item
                ns = int(t * 1e9)
                w.add_message(chans[topic], ns, json.dumps(rec, separators=(",", ":"), default=_num).encode(), ns)
                if scene and topic == "/smpc/tick" and t - last_scene >= 1.0 / self.scene_hz - 1e-6:
                    last_scene = t
                    for vt, payload in viz.scene_messages(rec):
                        data = payload if isinstance(payload, bytes) else json.dumps(payload, default=_num).encode()
                        w.add_message(chans[vt], ns, data, ns)
            w.finish()


def _num(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    return float(x)


def _read_torn(fh: Any, topic: str) -> list[tuple[Any, Any, Any]]:
    """(schema, channel, message) of a topic, record by record, up to where the file ends."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out = []
    try:
        for rec in StreamReader(fh, skip_magic=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None and ch.topic == topic:
                    out.append((schemas.get(ch.schema_id), ch, rec))
    except Exception:  # the torn end of a killed writer
        pass
    return out


def read_log(path: str | Path, topic: str = "/smpc/tick") -> Iterator[dict[str, Any]]:
    """The records of one topic, checking their schema name and version. A log cut short (the
    daemon killed: no summary, a torn last chunk) is read front to back up to the tear."""
    with open(path, "rb") as fh:
        try:
            messages = list(make_reader(fh).iter_messages(topics=[topic]))
        except Exception:  # no footer or summary: the file was not finished
            fh.seek(0)
            messages = _read_torn(fh, topic)
    for schema, _channel, message in messages:
        if schema is None or schema.name not in _SCHEMAS:
            raise ValueError(f"{path}: unknown log schema {schema.name if schema else None!r}")
        yield json.loads(message.data)
