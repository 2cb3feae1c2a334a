"""PX4's documented custom modes and the MAVLink numbers the daemon uses (pure, no pymavlink)."""

from __future__ import annotations

import struct

MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3),
    "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6), "ACRO": (5, 0), "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_BY_NUM = {v: k for k, v in MODES.items()}

CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_NAV_LAND = 21
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_SAFETY_ARMED = 128
LANDED_STATE_ON_GROUND = 1
LANDED_STATE_IN_AIR = 2
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}
MSG_LOCAL_POSITION_NED = 32
MSG_ATTITUDE_QUATERNION = 31
MSG_EXTENDED_SYS_STATE = 245
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_HOME_POSITION = 242
MSG_GLOBAL_POSITION_INT = 33


def mode_name(custom_mode: int) -> str:
    """HEARTBEAT.custom_mode -> PX4 mode name (main << 16 | sub << 24)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return _BY_NUM.get((main, sub), f"AUTO.{sub}")
    return _BY_NUM.get((main, 0), f"MODE{main}")


def mode_numbers(name: str) -> tuple[int, int]:
    """PX4 mode name -> (main, sub) for MAV_CMD_DO_SET_MODE param2/param3 (small numbers:
    PX4 casts param2 to uint8, so the packed word would be acknowledged and ignored)."""
    try:
        return MODES[name]
    except KeyError:
        raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(MODES)}") from None


# MAV_PARAM_TYPE: PX4 sends integer parameters as their int32 bits inside the float field
PARAM_TYPE_REAL32 = 9
PARAM_TYPE_INT32 = 6
PARAM_INT_TYPES = frozenset({1, 2, 3, 4, 5, 6})  # UINT8, INT8, UINT16, INT16, UINT32, INT32


def param_from_wire(value: float, param_type: int) -> float:
    """PARAM_VALUE.param_value as the parameter's value (int32 bits decoded)."""
    if param_type in PARAM_INT_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def param_to_wire(value: float, is_int: bool) -> tuple[float, int]:
    """(param_value, param_type) as PX4 sends a parameter."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], PARAM_TYPE_INT32
    return float(value), PARAM_TYPE_REAL32


def custom_mode_word(name: str) -> int:
    """HEARTBEAT.custom_mode of a PX4 mode (main << 16 | sub << 24)."""
    main, sub = mode_numbers(name)
    return (main << 16) | (sub << 24)
