"""Messages the companion sends to the GCS: STATUSTEXT and NAMED_VALUE_FLOAT (pure encoders)."""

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


def named_value_float_message(
    mav: mavlink.MAVLink, time_boot_ms: int, name: str, value: float
) -> mavlink.MAVLink_named_value_float_message:
    """NAMED_VALUE_FLOAT ``name`` (ASCII, at most 10 characters) = ``value``."""
    raw = name.encode("ascii")
    if not raw or len(raw) > NAME_LEN:
        raise ValueError(f"NAMED_VALUE_FLOAT name must have 1..10 ASCII characters, got {name!r}")
    return mav.named_value_float_encode(int(time_boot_ms) & 0xFFFFFFFF, raw, float(value))
