"""pymavlink glue shared by the daemon's link and the mock's endpoint: the writer that hands
pymavlink's encoded frames to a transport, and one datagram's parse (a datagram holds whole
frames, so the parser never carries a partial frame from one datagram into the next)."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402


class CallbackWriter:
    """File-like for pymavlink's MAVLink(file=...): write() hands each frame to a callback."""

    def __init__(self, send: Callable[[bytes], None]) -> None:
        self._send = send

    def write(self, buf: bytes) -> None:
        self._send(buf)


def new_mavlink(send: Callable[[bytes], None] | None, system: int = 0, component: int = 0) -> Any:
    """A MAVLink 2 encoder/parser (robust parsing: bad bytes become BAD_DATA, not exceptions)."""
    mav = mavlink.MAVLink(CallbackWriter(send) if send is not None else None, system, component)
    mav.robust_parsing = True
    return mav


def parse_datagram(mav: Any, data: bytes) -> tuple[list[Any], int]:
    """(valid messages, bad frames) of one datagram. pymavlink keeps its parse state in the
    MAVLink object; a datagram is whole, so that state is reset first (pymavlink has no public
    reset: these are the fields its own constructor sets)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:  # pymavlink raises on some malformed input even when robust
        return [], 1
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    return good, len(msgs) - len(good)


def sign(mav: Any, key: bytes, link_id: int = 0) -> None:
    """MAVLink 2 signing on one MAVLink object: outgoing frames signed, incoming ones checked;
    an unsigned or wrongly signed frame fails to decode (counted by the caller as bad data,
    and in mav.signing's badsig_count / reject_count)."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.allow_unsigned_callback = None
    # the signature's timestamp: 10 us since 2015-01-01 (MAVLink's epoch), from the wall clock
    import time

    mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)


def signing_counts(mav: Any) -> dict[str, int]:
    s = mav.signing
    return {"good": int(s.goodsig_count), "bad_signature": int(s.badsig_count), "unsigned": int(s.unsigned_count),
            "rejected": int(s.reject_count)}


def is_signed(m: Any) -> bool:
    """Whether a received message carried a (verified) MAVLink 2 signature."""
    return bool(getattr(m, "_signed", False))
