"""The ROS 2 message types the bridge speaks: rosbags' typestore of one distribution.

rosbags (de)serializes CDR, encapsulation header included, and computes the RIHS01 type
hashes rmw_zenoh puts in its keys; the typestore of each distribution has the common
interfaces. vision_msgs is not in it: its definitions (vision_msgs 4.x, the same for Humble
to Lyrical, as docs.ros.org shows them) are registered here. Nothing is serialized by hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

try:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    from rosbags.typesys.store import Nodetype
except ImportError as e:  # the `ros2` extra
    raise ImportError("the ROS 2 bridge needs rosbags: pip install 'smpc-offboard[ros2]'") from e

# vision_msgs 4.x (Humble and later): the fields only, the comments left out (a type hash
# depends on the fields, not on the comments)
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose":
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D":
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}

DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
PATH = "nav_msgs/msg/Path"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
MESSAGES = (DETECTION3D_ARRAY, POSE_COV_STAMPED, PATH, POSE_STAMPED, MARKER_ARRAY, DIAGNOSTIC_ARRAY)

_STORES = {"humble": "ROS2_HUMBLE", "jazzy": "ROS2_JAZZY", "kilted": "ROS2_KILTED", "lyrical": "ROS2_LYRICAL"}
NO_TYPE_HASH = "TypeHashNotSupported"  # rmw_zenoh on Humble, whose types have no hashes
_DTYPES = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
           "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
           "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def dds_type_name(ros_name: str) -> str:
    """`pkg/msg/Name` as DDS (and so rmw_zenoh) names it: `pkg::msg::dds_::Name_`."""
    pkg, kind, name = ros_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass(frozen=True)
class MessageType:
    ros_name: str     # vision_msgs/msg/Detection3DArray
    dds_name: str     # vision_msgs::msg::dds_::Detection3DArray_
    type_hash: str    # RIHS01_<64 hex>, or TypeHashNotSupported on Humble


class Schema:
    """One distribution's typestore: messages built, serialized and parsed by rosbags."""

    def __init__(self, distribution: str = "jazzy") -> None:
        if distribution not in _STORES:
            raise ValueError(f"distribution must be one of {', '.join(_STORES)}, got {distribution!r}")
        self.distribution = distribution
        self.store = get_typestore(getattr(Stores, _STORES[distribution]))
        extra: dict[str, Any] = {}
        for name, text in VISION_MSGS.items():
            extra.update(get_types_from_msg(text, name))
        self.store.register(extra)
        self.types = {n: self._type(n) for n in MESSAGES}

    def _type(self, ros_name: str) -> MessageType:
        h = NO_TYPE_HASH if self.distribution == "humble" else self.store.hash_rihs01(ros_name)
        return MessageType(ros_name, dds_type_name(ros_name), h)

    @property
    def gid_size(self) -> int:
        """RMW_GID_STORAGE_SIZE: 24 bytes on Humble, 16 from Iron on."""
        return 24 if self.distribution == "humble" else 16

    def serialize(self, msg: Any, ros_name: str) -> bytes:
        """CDR, little endian, with its 4-byte encapsulation header."""
        return bytes(self.store.serialize_cdr(msg, ros_name))

    def deserialize(self, payload: bytes | memoryview, ros_name: str) -> Any:
        """The message; rosbags' SerdeError (or another ValueError) for a payload that is not one."""
        return self.store.deserialize_cdr(payload, ros_name)

    def blank(self, ros_name: str, **fields: Any) -> Any:
        """A message of this type with every field zero or empty, then `fields` set."""
        _, defs = self.store.fielddefs[ros_name]
        values = {name: self._zero(desc) for name, desc in defs if name not in fields}
        return self.store.types[ros_name](**values, **fields)

    def _zero(self, desc: tuple[Any, Any]) -> Any:
        kind, arg = desc
        if kind == Nodetype.BASE:
            base = arg[0]
            return "" if base in ("string", "wstring") else False if base == "bool" else _DTYPES[base](0).item()
        if kind == Nodetype.NAME:
            return self.blank(arg)
        inner, size = arg   # ARRAY (fixed size) or SEQUENCE (size 0 or a bound)
        count = size if kind == Nodetype.ARRAY else 0
        if inner[0] == Nodetype.BASE and inner[1][0] in _DTYPES:
            return np.zeros(count, dtype=_DTYPES[inner[1][0]])
        return [self._zero(inner) for _ in range(count)]

    def msg(self, ros_name: str, **fields: Any) -> Any:
        """The type's class, constructed with every field given (no defaults: a slip is a TypeError)."""
        return self.store.types[ros_name](**fields)
