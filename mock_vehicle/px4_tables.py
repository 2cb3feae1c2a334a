"""PX4's numbers as the mock speaks them: custom modes, the MAV_CMDs it answers, COMMAND_ACK
results, landed states and PX4's int32-in-float parameter encoding.

Written out from PX4's documentation and MAVLink's common dialect (px4-offboard-facts.md),
not taken from the product's table: a wrong mode number there must not be mirrored here
(tests/test_px4_tables.py holds both to PX4's documented numbers). Pure: no pymavlink, so
the autopilot that imports it stays free of the wire.
"""

from __future__ import annotations

import struct
from enum import Enum, IntEnum

MAIN_MODE_AUTO = 4  # the one main mode whose sub mode means something


class Mode(Enum):
    """PX4's modes, valued (main mode, sub mode) as in PX4's px4_custom_mode.h."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)  # "Hold" in QGroundControl
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def main(self) -> int:
        return int(self.value[0])

    @property
    def sub(self) -> int:
        return int(self.value[1])

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: the main mode in bits 16-23, the sub mode in bits 24-31."""
        return (self.main << 16) | (self.sub << 24)

    @property
    def is_auto(self) -> bool:
        return self.main == MAIN_MODE_AUTO

    @property
    def px4_name(self) -> str:
        """PX4's name of the mode (AUTO.LOITER, OFFBOARD, ...)."""
        return self.name.replace("AUTO_", "AUTO.")

    @staticmethod
    def from_numbers(main: int, sub: int) -> Mode | None:
        """The mode of MAV_CMD_DO_SET_MODE's (param2, param3); outside AUTO the sub mode is ignored."""
        key = (main, sub if main == MAIN_MODE_AUTO else 0)
        return next((m for m in Mode if m.value == key), None)


class Cmd(IntEnum):
    """The MAV_CMDs the mock answers (any other gets UNSUPPORTED)."""

    NAV_LOITER_UNLIM = 17
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    COMPONENT_ARM_DISARM = 400
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520


class Result(IntEnum):
    """MAV_RESULT, COMMAND_ACK.result."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(IntEnum):
    """MAV_LANDED_STATE, EXTENDED_SYS_STATE.landed_state."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


MODE_FLAG_CUSTOM_MODE_ENABLED = 1  # MAV_MODE_FLAG bit that DO_SET_MODE's param1 must carry
FORCE_ARM_MAGIC = 21196            # COMPONENT_ARM_DISARM param2: arm or disarm whatever the checks say


class ParamType(IntEnum):
    """MAV_PARAM_TYPE, the types PX4's parameters have."""

    INT32 = 6
    REAL32 = 9


# MAV_PARAM_TYPE UINT8 .. INT32: a sender that claims one of these sends the integer's bits
INT_PARAM_TYPES = frozenset(range(1, 7))

# PX4 declares these INT32 (the rest of the mock's parameters are FLOAT)
INT_PARAMS = frozenset({"COM_OBL_RC_ACT", "COM_RCL_EXCEPT", "COM_RC_IN_MODE", "MAV_SYS_ID", "MAV_TYPE",
                        "SYS_AUTOSTART"})


def int32_in_float(value: int) -> float:
    """PX4's bytewise encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): an int32
    parameter travels as its four bytes reinterpreted as PARAM_VALUE's float32."""
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def float_as_int32(value: float) -> int:
    """The inverse of int32_in_float: the int32 whose bytes the float32 field carries."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


def param_to_wire(name: str, value: float) -> tuple[float, int]:
    """(PARAM_VALUE.param_value, param_type) as PX4 sends this parameter."""
    if name in INT_PARAMS:
        return int32_in_float(int(value)), int(ParamType.INT32)
    return float(value), int(ParamType.REAL32)


def param_from_wire(name: str, value: float, param_type: int) -> float:
    """A PARAM_SET's value: an integer parameter's bits whatever type the sender claimed, and
    any parameter sent with an integer type decoded from its bits."""
    if name in INT_PARAMS or param_type in INT_PARAM_TYPES:
        return float(float_as_int32(value))
    return float(value)
