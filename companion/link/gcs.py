"""Messages the companion sends to the GCS: STATUSTEXT and NAMED_VALUE_FLOAT (pure encoders).

A STATUSTEXT longer than its 50-byte field goes out in chunks, as MAVLink 2 specifies: one
nonzero ``id`` for the whole text, ``chunk_seq`` counting from 0, every chunk but the last
full (50 bytes), the last shorter (an empty one when the text fills its chunks exactly). A
receiver joins the chunks' BYTES before decoding them: a UTF-8 character may straddle two.
"""

from __future__ import annotations

import itertools

from pymavlink.dialects.v20 import common as mavlink

STATUSTEXT_LEN = 50
NAME_LEN = 10
_ids = itertools.count(1)


def statustext_messages(
    mav: mavlink.MAVLink, severity: int, text: str
) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT(s) for ``text`` (MAV_SEVERITY); long text is split into 50-byte chunks
    sharing one nonzero ``id`` with increasing ``chunk_seq``, as MAVLink 2 specifies."""
    if not 0 <= severity <= 7:
        raise ValueError(f"severity must be a MAV_SEVERITY (0..7), got {severity}")
    raw = text.encode("utf-8", errors="replace")
    chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, max(len(raw), 1), STATUSTEXT_LEN)]
    if len(chunks) == 1:
        return [mav.statustext_encode(severity, chunks[0], 0, 0)]
    if len(raw) % STATUSTEXT_LEN == 0:
        chunks.append(b"")  # a short (empty) last chunk tells the receiver the text ended
    msg_id = next(_ids) % 0xFFFF + 1
    return [mav.statustext_encode(severity, chunk, msg_id, seq) for seq, chunk in enumerate(chunks)]


def statustext_bytes(msg: object) -> bytes:
    """The text of a received STATUSTEXT as bytes, up to its first NUL (pymavlink decodes the
    field as ASCII, so the raw bytes are what a chunked UTF-8 text is joined from)."""
    raw = getattr(msg, "_text_raw", None)
    if not isinstance(raw, bytes | bytearray):
        text = getattr(msg, "text", b"")
        raw = text.encode("utf-8", errors="replace") if isinstance(text, str) else bytes(text)
    return bytes(raw).split(b"\x00", 1)[0]


def ascii_only(text: str) -> str:
    """``text`` with every non-ASCII character replaced by ``?`` (one byte each), for senders
    that carry the field as a JSON string (MAVSDK's mavlink_direct) and would otherwise
    re-encode it to a different length."""
    return text.encode("ascii", errors="replace").decode("ascii")


def named_value_float_message(
    mav: mavlink.MAVLink, time_boot_ms: int, name: str, value: float
) -> mavlink.MAVLink_named_value_float_message:
    """NAMED_VALUE_FLOAT ``name`` (ASCII, at most 10 characters) = ``value``."""
    raw = name.encode("ascii")
    if not raw or len(raw) > NAME_LEN:
        raise ValueError(f"NAMED_VALUE_FLOAT name must have 1..10 ASCII characters, got {name!r}")
    return mav.named_value_float_encode(int(time_boot_ms) & 0xFFFFFFFF, raw, float(value))
