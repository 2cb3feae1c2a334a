"""The mock's MAVLink 2 glue: pymavlink's encoder and parser for UDP sockets the mock owns.

Written for the mock from pymavlink's and MAVLink's behaviour, apart from the product's link
on purpose (design.md, "Where code lives"): an encoding or signing bug there must not be
mirrored here. pymavlink's `mavutil` connections are not used: its `udpin` answers every
address that ever sent it a datagram, and the mock's links lock onto one peer.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# MAVLink 2 signing timestamps count 10 us since 2015-01-01 00:00 UTC
SIGNING_EPOCH_UNIX_S = 1420070400
SIGNING_TICKS_PER_S = 100_000
SIGNING_KEY_BYTES = 32


class _FrameSink:
    """The file pymavlink writes encoded frames to: each write is one frame, one datagram."""

    def __init__(self, send: Callable[[bytes], None]) -> None:
        self._send = send

    def write(self, frame: bytes) -> None:
        self._send(frame)


def new_mavlink(send: Callable[[bytes], None], sysid: int, compid: int) -> mavlink.MAVLink:
    """A MAVLink 2 encoder (frames to `send`) and parser that turns bad bytes into BAD_DATA
    messages instead of exceptions (pymavlink's robust parsing)."""
    mav = mavlink.MAVLink(_FrameSink(send), sysid, compid)
    mav.robust_parsing = True
    return mav


def _restart_parser(mav: mavlink.MAVLink) -> None:
    # pymavlink has no reset: these are the parse fields its constructor sets
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def parse_datagram(mav: mavlink.MAVLink, data: bytes) -> tuple[list[Any], int]:
    """(valid messages, bad frames) of one UDP datagram.

    pymavlink parses a byte stream and keeps an incomplete frame for the next read; a datagram
    holds whole frames, so each is parsed afresh and an incomplete frame at its end is a bad
    one (otherwise a truncated datagram would be glued to the next). A frame whose message id
    the common dialect lacks is bad too: pymavlink returns it before checking its CRC or its
    signature, so nothing about it is known to be true."""
    _restart_parser(mav)
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:  # hostile input must never stop the vehicle: one bad datagram, counted
        _restart_parser(mav)
        return [], 1
    good = [m for m in msgs if m.get_type() != "BAD_DATA" and not isinstance(m, mavlink.MAVLink_unknown)]
    bad = len(msgs) - len(good)
    if mav.buf_len() > 0:
        bad += 1
        _restart_parser(mav)
    return good, bad


def _reject_unsigned(_mav: mavlink.MAVLink, _msg_id: int) -> bool:
    # pymavlink counts the frames it refuses (reject_count) only when it has a callback to ask
    return False


def setup_signing(mav: mavlink.MAVLink, key: bytes, link_id: int = 0, now_unix_s: float | None = None) -> None:
    """MAVLink 2 signing on one link: every outgoing frame signed with `key`; an incoming
    frame unsigned, wrongly signed or replayed (an old timestamp) fails to decode (BAD_DATA)
    and is counted in signing_counts."""
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"a MAVLink 2 signing key has {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    now = time.time() if now_unix_s is None else now_unix_s
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.link_id = link_id
    s.allow_unsigned_callback = _reject_unsigned
    s.timestamp = int((max(now, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)


def signing_counts(mav: mavlink.MAVLink) -> dict[str, int]:
    """Frames with a good signature, with a bad one, and refused (unsigned or badly signed)."""
    s = mav.signing
    return {"good": int(s.goodsig_count), "bad_signature": int(s.badsig_count), "rejected": int(s.reject_count)}


def is_signed(msg: Any) -> bool:
    """Whether a received message carried a signature that checked out."""
    return bool(msg.get_signed())


class SigningKeyError(ValueError):
    """A signing key file that cannot be used (the message names the file and why)."""


def load_signing_key(path: str | Path) -> bytes:
    """The signing secret from a file: its 32 bytes as 64 hex characters on one line."""
    p = Path(path)
    try:
        text = p.read_text().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise SigningKeyError(f"{p}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(text) != 2 * SIGNING_KEY_BYTES or len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"{p}: want the {SIGNING_KEY_BYTES}-byte secret as {2 * SIGNING_KEY_BYTES} hex "
                              f"characters on one line, got {len(text)} characters")
    return key
