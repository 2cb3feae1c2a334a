"""The mock's own MAVLink glue (mock_vehicle.mavlink_io): one datagram's parse, MAVLink 2
signing, the signing key file. pymavlink on the other side, in process (the loopback tests
fly it over UDP: test_mock_protocol, test_signing_loopback)."""

import os
import struct
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mock_vehicle import mavlink_io as mio  # noqa: E402

KEY = bytes(range(32))
NOW_UNIX_S = 1_800_000_000.0  # 2027-01-15


def _frames(sent: list[bytes]) -> mavlink.MAVLink:
    return mio.new_mavlink(sent.append, 1, 1)


def _heartbeat(mav: mavlink.MAVLink) -> bytes:
    return bytes(mav.heartbeat_encode(2, 12, 0x81, 6 << 16, 4).pack(mav))


def test_the_encoder_hands_each_frame_to_send() -> None:
    sent: list[bytes] = []
    mav = _frames(sent)
    mav.heartbeat_send(2, 12, 0x81, 6 << 16, 4)
    mav.command_ack_send(176, 0, 0, 0, 255, 190)
    assert len(sent) == 2 and all(f[0] == 0xFD for f in sent)  # MAVLink 2, one frame per call
    rx = mio.new_mavlink(lambda _b: None, 255, 190)
    (hb,), _ = mio.parse_datagram(rx, sent[0])
    assert (hb.get_type(), hb.custom_mode, hb.get_srcSystem(), hb.get_srcComponent()) == ("HEARTBEAT", 6 << 16, 1, 1)


def test_a_datagram_is_parsed_whole_and_alone() -> None:
    tx = mavlink.MAVLink(None, 255, 190)
    rx = mio.new_mavlink(lambda _b: None, 1, 1)
    a, b = _heartbeat(tx), bytes(tx.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx))
    good, bad = mio.parse_datagram(rx, a + b)
    assert [m.get_type() for m in good] == ["HEARTBEAT", "COMMAND_LONG"] and bad == 0
    assert mio.parse_datagram(rx, b"") == ([], 0)
    # a truncated frame is one bad frame, and is not glued to the next datagram
    assert mio.parse_datagram(rx, b[:-4]) == ([], 1)
    good, bad = mio.parse_datagram(rx, b[-4:] + a)
    assert [m.get_type() for m in good] == ["HEARTBEAT"] and bad == 1
    # garbage before a frame: counted, and the frame still read
    good, bad = mio.parse_datagram(rx, b"\x00\x01\x02" + a)
    assert [m.get_type() for m in good] == ["HEARTBEAT"] and bad == 1
    # a corrupted CRC
    good, bad = mio.parse_datagram(rx, a[:-1] + bytes([a[-1] ^ 0xFF]))
    assert good == [] and bad == 1


def test_a_message_id_outside_the_dialect_is_bad_data() -> None:
    # pymavlink returns such a frame before its CRC check: it proves nothing
    tx = mavlink.MAVLink(None, 255, 190)
    f = bytearray(_heartbeat(tx))
    f[7:10] = (0x123456).to_bytes(3, "little")
    assert mio.parse_datagram(mio.new_mavlink(lambda _b: None, 1, 1), bytes(f)) == ([], 1)


def test_random_bytes_are_each_counted_and_never_raise() -> None:
    rng = np.random.default_rng(28)
    rx = mio.new_mavlink(lambda _b: None, 1, 1)
    for _ in range(3000):
        data = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:  # half of them look like MAVLink 2 at first
            data = b"\xfd" + data
        good, bad = mio.parse_datagram(rx, data)
        assert good == [] and bad >= 1, data.hex()
    assert [m.get_type() for m in mio.parse_datagram(rx, _heartbeat(mavlink.MAVLink(None, 2, 1)))[0]] == ["HEARTBEAT"]


def _signature(frame: bytes) -> tuple[int, int]:
    """(link id, timestamp) of a signed MAVLink 2 frame's 13-byte trailer."""
    trailer = frame[-13:]
    return trailer[0], int.from_bytes(trailer[1:7], "little")


def test_signing_signs_what_it_sends_and_refuses_the_rest() -> None:
    sent: list[bytes] = []
    vehicle = _frames(sent)
    mio.setup_signing(vehicle, KEY, now_unix_s=NOW_UNIX_S)
    vehicle.heartbeat_send(2, 12, 0x81, 6 << 16, 4)
    (frame,) = sent
    assert frame[2] & 0x01 and len(frame) == 12 + 9 + 13   # incompat flag, header + HEARTBEAT + signature
    assert _signature(frame) == (0, int((NOW_UNIX_S - 1420070400) * 100_000))
    # a client with the key reads it; the vehicle reads the client's signed frames
    client = mio.new_mavlink(lambda _b: None, 255, 190)
    mio.setup_signing(client, KEY, now_unix_s=NOW_UNIX_S)
    (hb,), bad = mio.parse_datagram(client, frame)
    assert bad == 0 and mio.is_signed(hb)
    signed = bytes(client.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(client))
    (cmd,), bad = mio.parse_datagram(vehicle, signed)
    assert bad == 0 and mio.is_signed(cmd) and cmd.command == 400
    # unsigned, signed with another key, replayed: each refused and counted
    plain = mavlink.MAVLink(None, 255, 190)
    thief = mavlink.MAVLink(None, 255, 190)
    thief.signing.secret_key, thief.signing.sign_outgoing = bytes(32), True
    thief.signing.timestamp = _signature(signed)[1] + 10
    for data in (bytes(plain.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(plain)),
                 bytes(thief.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(thief)),
                 signed):
        assert mio.parse_datagram(vehicle, data) == ([], 1)
    assert mio.signing_counts(vehicle) == {"good": 1, "bad_signature": 2, "rejected": 3}
    # without a key the same link reads unsigned frames and is not signed
    open_link = mio.new_mavlink(lambda _b: None, 1, 1)
    (m,), _ = mio.parse_datagram(open_link, _heartbeat(plain))
    assert not mio.is_signed(m) and mio.signing_counts(open_link) == {"good": 0, "bad_signature": 0, "rejected": 0}


def test_a_signing_key_must_have_32_bytes() -> None:
    with pytest.raises(ValueError, match="32 bytes, got 16"):
        mio.setup_signing(mio.new_mavlink(lambda _b: None, 1, 1), bytes(16))


def test_the_signing_key_file(tmp_path: Path) -> None:
    good = tmp_path / "mavlink.key"
    good.write_text(KEY.hex().upper() + "\n")
    assert mio.load_signing_key(good) == KEY
    cases = {"short.key": KEY.hex()[:-1], "not-hex.key": "g" * 64, "spaced.key": " ".join([KEY.hex()[:32],
             KEY.hex()[32:63]]), "two.key": KEY.hex() + "\n" + KEY.hex()}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(mio.SigningKeyError, match=f"{name}: want the 32-byte secret as 64 hex characters"):
            mio.load_signing_key(tmp_path / name)
    (tmp_path / "binary.key").write_bytes(struct.pack("<4d", 1.5, -2.0, 3.0, 0.1) + b"\xff\xfe")
    with pytest.raises(mio.SigningKeyError, match="binary.key: cannot read"):
        mio.load_signing_key(tmp_path / "binary.key")
    with pytest.raises(mio.SigningKeyError, match="missing.key: cannot read"):
        mio.load_signing_key(tmp_path / "missing.key")
