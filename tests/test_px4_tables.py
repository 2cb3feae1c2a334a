"""PX4's numbers, written out here literally from PX4's documentation (px4-offboard-facts.md,
"Modes") and MAVLink's common dialect as pymavlink defines it. The product's table
(smpc_offboard.io.mavlink.px4) and the mock's (mock_vehicle.px4_tables) are each held to
them: the two are independent on purpose, and a wrong number in one must not pass because
the other has the same."""

import os
import struct

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mock_vehicle import px4_tables as mock  # noqa: E402
from smpc_offboard.io.mavlink import px4 as product  # noqa: E402

# PX4's custom modes: name -> (main mode, sub mode)
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0),
    "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
    "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
# HEARTBEAT.custom_mode, main << 16 | sub << 24, each word written out (OFFBOARD as documented)
PX4_CUSTOM_MODE = {
    "MANUAL": 0x00010000, "ALTCTL": 0x00020000, "POSCTL": 0x00030000,
    "AUTO.TAKEOFF": 0x02040000, "AUTO.LOITER": 0x03040000, "AUTO.MISSION": 0x04040000, "AUTO.RTL": 0x05040000,
    "AUTO.LAND": 0x06040000, "ACRO": 0x00050000, "OFFBOARD": 0x00060000, "STABILIZED": 0x00070000,
}
# MAV_CMD numbers an offboard client and PX4 exchange, and pymavlink's names of them
COMMANDS = {176: "DO_SET_MODE", 400: "COMPONENT_ARM_DISARM", 511: "SET_MESSAGE_INTERVAL", 512: "REQUEST_MESSAGE",
            21: "NAV_LAND"}
RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 5: "IN_PROGRESS"}


def test_the_documented_table_is_self_consistent() -> None:
    # guards the literals above against a typo that both tables could then share
    assert all(PX4_CUSTOM_MODE[n] == main << 16 | sub << 24 for n, (main, sub) in PX4_MODES.items())
    assert len(set(PX4_MODES.values())) == len(PX4_MODES) == 11
    assert PX4_CUSTOM_MODE["OFFBOARD"] == 6 * 65536


def test_the_products_mode_table_is_px4s() -> None:
    assert product.MODES == PX4_MODES
    for name, word in PX4_CUSTOM_MODE.items():
        assert product.custom_mode_word(name) == word, name
        assert product.mode_name(word) == name, name
        assert product.mode_numbers(name) == PX4_MODES[name], name


def test_the_mocks_mode_table_is_px4s() -> None:
    assert {m.px4_name: m.value for m in mock.Mode} == PX4_MODES
    for m in mock.Mode:
        assert m.custom_mode == PX4_CUSTOM_MODE[m.px4_name], m
        assert (m.main, m.sub) == PX4_MODES[m.px4_name] and m.is_auto == (m.main == 4)
        assert mock.Mode.from_numbers(m.main, m.sub) is m
    # DO_SET_MODE: outside AUTO PX4 ignores the sub mode; unknown numbers are no mode
    assert mock.Mode.from_numbers(6, 3) is mock.Mode.OFFBOARD
    assert mock.Mode.from_numbers(4, 0) is None and mock.Mode.from_numbers(4, 9) is None
    assert mock.Mode.from_numbers(8, 0) is None and mock.Mode.from_numbers(0, 0) is None


def test_the_command_numbers_are_mavlinks() -> None:
    for number, name in COMMANDS.items():
        assert getattr(mavlink, f"MAV_CMD_{name}") == number, name
        assert mock.Cmd[name] == number, name
    assert (product.CMD_DO_SET_MODE, product.CMD_COMPONENT_ARM_DISARM, product.CMD_SET_MESSAGE_INTERVAL,
            product.CMD_REQUEST_MESSAGE, product.CMD_NAV_LAND) == tuple(COMMANDS)
    for c in mock.Cmd:  # and every other command the mock answers
        assert getattr(mavlink, f"MAV_CMD_{c.name}") == c.value, c


def test_results_landed_states_and_flags_are_mavlinks() -> None:
    for number, name in RESULTS.items():
        assert getattr(mavlink, f"MAV_RESULT_{name}") == number
    # (the product also names 6 CANCELLED, which MAVLink's common.xml has and pymavlink 2.4.50 lacks)
    assert {k: v for k, v in product.RESULT_NAMES.items() if k in RESULTS} == RESULTS
    assert {r.name: r.value for r in mock.Result} == {n: v for v, n in RESULTS.items() if v <= 4}
    assert {s.name: s.value for s in mock.LandedState} == {"ON_GROUND": 1, "IN_AIR": 2, "TAKEOFF": 3, "LANDING": 4}
    for s in mock.LandedState:
        assert getattr(mavlink, f"MAV_LANDED_STATE_{s.name}") == s.value
    assert (product.LANDED_STATE_ON_GROUND, product.LANDED_STATE_IN_AIR) == (1, 2)
    assert mock.MODE_FLAG_CUSTOM_MODE_ENABLED == product.MODE_FLAG_CUSTOM_MODE_ENABLED == 1
    assert mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED == 1 and product.MODE_FLAG_SAFETY_ARMED == 128
    assert mavlink.MAV_MODE_FLAG_SAFETY_ARMED == 128
    assert mock.FORCE_ARM_MAGIC == 21196


def test_parameter_types_are_mavlinks() -> None:
    assert (mock.ParamType.INT32, mock.ParamType.REAL32) == (product.PARAM_TYPE_INT32, product.PARAM_TYPE_REAL32)
    assert (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32) == (6, 9)
    ints = {getattr(mavlink, f"MAV_PARAM_TYPE_{t}") for t in ("UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32")}
    assert mock.INT_PARAM_TYPES == product.PARAM_INT_TYPES == ints


# int32 parameters as their bytes in the float field (PX4's PARAM_ENCODE_BYTEWISE), little-endian
INT32_BYTES = {0: "00000000", 1: "01000000", 4: "04000000", 10040: "38270000", -1: "ffffffff",
               2**31 - 1: "ffffff7f", -2**31: "00000080"}


@pytest.mark.parametrize("value", list(INT32_BYTES))
def test_int32_parameters_travel_as_their_bits(value: int) -> None:
    wire, ptype = mock.param_to_wire("COM_RCL_EXCEPT", float(value))
    assert ptype == 6 and struct.pack("<f", wire).hex() == INT32_BYTES[value]
    p_wire, p_type = product.param_to_wire(float(value), True)
    assert p_type == 6 and struct.pack("<f", p_wire).hex() == INT32_BYTES[value]
    # and back, through pymavlink's encoder and parser as the field really travels
    tx, rx = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 255, 190)
    (msg,) = rx.parse_buffer(tx.param_value_encode(b"COM_RCL_EXCEPT", wire, ptype, 1, 0).pack(tx)) or []
    assert mock.param_from_wire("COM_RCL_EXCEPT", msg.param_value, msg.param_type) == value
    assert product.param_from_wire(msg.param_value, msg.param_type) == value
    # an integer parameter whose sender claimed REAL32 is still read from its bits
    assert mock.param_from_wire("COM_RCL_EXCEPT", msg.param_value, 9) == value


def test_float_parameters_travel_as_floats() -> None:
    assert mock.param_to_wire("MPC_THR_HOVER", 0.5) == (0.5, 9) == product.param_to_wire(0.5, False)
    assert mock.param_from_wire("MPC_THR_HOVER", 0.25, 9) == 0.25 == product.param_from_wire(0.25, 9)
    assert mock.param_from_wire("MPC_THR_HOVER", struct.unpack("<f", bytes.fromhex("04000000"))[0], 6) == 4.0
