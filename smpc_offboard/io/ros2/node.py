"""A ROS 2 node on rmw_zenoh without ROS 2: one Zenoh client session of the ROS 2 router, the
node's liveliness token, publishers that stamp every sample with rmw_zenoh's attachment, and
subscriptions; each endpoint announced by its own token so `ros2 node list`, `ros2 topic
list -t` and `ros2 topic info` see it.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from smpc_offboard.io.ros2 import graph
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.ros2.schema import MessageType, Schema

log = logging.getLogger(__name__)


def session_config(cfg: Ros2Config) -> zenoh.Config:
    """A client of the router (rmw_zenohd), multicast scouting off; or the given JSON5 file."""
    if cfg.config_file:
        return zenoh.Config.from_file(cfg.config_file)
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([cfg.router]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", json.dumps(int(cfg.connect_timeout_s * 1000)))
    return c


class Publisher:
    """One ROS 2 publisher: CDR payloads put with the attachment (sequence from 1, source
    time, the endpoint's GID). Put from one thread (the bridge's)."""

    def __init__(self, session: zenoh.Session, key: str, token: str, gid: bytes,
                 congestion: zenoh.CongestionControl) -> None:
        self.key, self.token_key, self.gid = key, token, gid
        self._pub = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_CDR,
                                              congestion_control=congestion)
        self._token = session.liveliness().declare_token(token)
        self.sent = 0

    def put(self, cdr: bytes, t_wall_s: float | None = None) -> None:
        self.sent += 1
        t_ns = int((time.time() if t_wall_s is None else t_wall_s) * 1e9)
        self._pub.put(cdr, attachment=graph.encode_attachment(self.sent, t_ns, self.gid))

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


@dataclass
class Subscription:
    key: str
    token_key: str
    sub: Any
    token: Any

    def close(self) -> None:
        self.token.undeclare()
        self.sub.undeclare()


class Ros2Node:
    """The daemon's node on the graph. `open()` connects (ConnectionError if the router is not
    there within the timeout); endpoints are declared after it; `close()` undeclares all."""

    def __init__(self, cfg: Ros2Config, schema: Schema) -> None:
        self.cfg, self.schema = cfg, schema
        self.session: zenoh.Session | None = None
        self.node: graph.Node | None = None
        self._node_token: Any = None
        self._next_id = 1
        self._endpoints: list[Publisher | Subscription] = []
        self._lock = threading.Lock()

    def open(self) -> None:
        try:
            self.session = zenoh.open(session_config(self.cfg))
        except Exception as e:  # zenoh's ZError: no router there, a bad config file
            where = self.cfg.config_file or self.cfg.router
            raise ConnectionError(f"ros2: cannot reach the ROS 2 router at {where}: {e}") from None
        zid = str(self.session.info.zid())
        self.node = graph.Node(self.cfg.domain_id, zid, self.cfg.node_name, self.cfg.namespace)
        self._node_token = self.session.liveliness().declare_token(self.node.token())

    def topic(self, name: str) -> str:
        return graph.qualify(name, self.cfg.namespace)

    def _entity(self) -> int:
        with self._lock:
            self._next_id += 1
            return self._next_id - 1

    def _keys(self, topic: str, t: MessageType, kind: graph.EntityKind, qos: graph.Qos) -> tuple[str, str]:
        assert self.node is not None, "open() first"
        token = self.node.endpoint_token(self._entity(), kind, self.topic(topic), t.dds_name, t.type_hash, qos)
        return graph.data_key(self.cfg.domain_id, self.topic(topic), t.dds_name, t.type_hash), token

    def publisher(self, topic: str, ros_type: str, depth: int = 10) -> Publisher:
        """Reliable, volatile, keep last `depth` (samples dropped, never blocking, when a link is full)."""
        assert self.session is not None
        key, token = self._keys(topic, self.schema.types[ros_type], graph.PUBLISHER, graph.Qos(True, depth))
        p = Publisher(self.session, key, token, graph.gid(token, self.schema.gid_size), zenoh.CongestionControl.DROP)
        self._endpoints.append(p)
        return p

    def subscribe(self, topic: str, ros_type: str, on_sample: Callable[[Any], None], depth: int = 10) -> Subscription:
        """Best effort (matches any publisher's reliability). The Zenoh subscription takes every
        type on the topic, `<domain>/<topic>/*/*`, so a publisher of another type or hash is
        heard and counted rather than silently missed; `on_sample` runs on Zenoh's threads."""
        assert self.session is not None
        key, token = self._keys(topic, self.schema.types[ros_type], graph.SUBSCRIPTION, graph.Qos(False, depth))
        any_type = f"{self.cfg.domain_id}/{self.topic(topic).strip('/')}/*/*"
        s = Subscription(key, token, self.session.declare_subscriber(any_type, on_sample),
                         self.session.liveliness().declare_token(token))
        self._endpoints.append(s)
        return s

    def close(self) -> None:
        for e in self._endpoints:
            try:
                e.close()
            except Exception as ex:  # a closing session must not stop the others' undeclaring
                log.debug("ros2: undeclare: %s", ex)
        self._endpoints.clear()
        if self._node_token is not None:
            self._node_token.undeclare()
            self._node_token = None
        if self.session is not None:
            self.session.close()
            self.session = None
