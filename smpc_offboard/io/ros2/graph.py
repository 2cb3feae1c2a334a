"""rmw_zenoh's naming on the wire: data keys, liveliness tokens, GIDs, QoS, the attachment.

As rmw_zenoh_cpp writes them (its design doc and liveliness_utils / attachment_helpers;
checked in the tests against bytes captured from rmw_zenoh_cpp 0.2.13, Jazzy):
- data: `<domain>/<topic without its outer slashes>/<DDS type name>/<type hash>`;
- liveliness: `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/
  <node>[/<topic>/<type>/<hash>/<qos>]`, every '/' inside a part mangled to '%';
- an entity's GID: XXH3-128 of its liveliness key (low 64 bits, then high, little endian);
- the attachment every sample carries (rmw_zenoh's subscribers drop a sample without one):
  sequence number (int64), source timestamp (int64 ns), GID (a sequence of bytes), in
  Zenoh's own serialization (zenoh.ext, the same as zenoh-cpp's ext::Serializer).
Pure: strings and bytes in and out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

try:
    import xxhash
except ImportError as e:  # the `ros2` extra
    raise ImportError("the ROS 2 bridge needs xxhash: pip install 'smpc-offboard[ros2]'") from e
from zenoh import ZBytes
from zenoh.ext import Int64, UInt8, z_deserialize, z_serialize

ADMIN_SPACE = "@ros2_lv"
EntityKind = Literal["MP", "MS"]
NODE = "NN"
PUBLISHER: EntityKind = "MP"
SUBSCRIPTION: EntityKind = "MS"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def qualify(topic: str, namespace: str = "/") -> str:
    """A topic name as ROS 2 resolves it: absolute as is, relative under the node's namespace."""
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


def data_key(domain_id: int, topic: str, dds_type: str, type_hash: str) -> str:
    return f"{domain_id}/{topic.strip('/')}/{dds_type}/{type_hash}"


@dataclass(frozen=True)
class Qos:
    """The part of a QoS profile a liveliness token carries; each policy at rmw_zenoh's
    default (reliable, volatile, keep last 42, durations infinite) is written as nothing."""

    reliable: bool = True
    depth: int = 10

    def token(self) -> str:
        rel = "" if self.reliable else "2"   # RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT
        depth = "" if self.depth == 42 else str(self.depth)
        # reliability : durability : history , depth : deadline s , ns : lifespan s , ns : liveliness , s , ns
        return f"{rel}::,{depth}:,:,:,,"


@dataclass(frozen=True)
class Node:
    domain_id: int
    zid: str            # the Zenoh session's id, as zenoh prints it
    name: str
    namespace: str = "/"
    enclave: str = "/"
    node_id: int = 0

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}")

    def token(self) -> str:
        """The node's liveliness key (`ros2 node list`)."""
        return self._prefix(self.node_id, NODE)

    def endpoint_token(self, entity_id: int, kind: EntityKind, topic: str, dds_type: str, type_hash: str,
                       qos: Qos) -> str:
        """A publisher's or a subscription's liveliness key (`ros2 topic list -t`, `ros2 topic info`)."""
        return (f"{self._prefix(entity_id, kind)}/{mangle(topic)}/{mangle(dds_type)}/{mangle(type_hash)}/"
                f"{qos.token()}")


def gid(liveliness_key: str, size: int = 16) -> bytes:
    """The entity's GID as rmw_zenoh derives it (zero-padded to the distribution's size)."""
    h = xxhash.xxh3_128_intdigest(liveliness_key.encode())
    return h.to_bytes(16, "little") + bytes(size - 16)


def encode_attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    return z_serialize((Int64(sequence_number), Int64(source_timestamp_ns),
                        [UInt8(b) for b in source_gid])).to_bytes()


def decode_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID); ValueError for bytes that are not one."""
    try:
        seq, ts, g = z_deserialize(tuple[Int64, Int64, list[UInt8]], ZBytes(raw))  # type: ignore[misc]
    except Exception as e:  # zenoh's ZDeserializeError, or a type it refuses
        raise ValueError(f"not an rmw_zenoh attachment: {e}") from None
    return int(seq), int(ts), bytes(int(b) for b in g)
