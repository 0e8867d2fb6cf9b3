"""The SITL's frame datagrams (docs/frame-protocol.md): parsing and reassembly, no I/O.

Header: 28 bytes little-endian ``<4sBBHHHIQI`` = magic ``b"IBVF"``, version 1, flags (bit 0:
colour, bit 1: raw rows instead of a JPEG), chunk_index, chunk_count, width (raw frames' width
in px, else 0), frame_number, capture_time_us (autopilot clock), payload_size; then bytes
``[k*60000, min((k+1)*60000, size))`` of the payload.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

HEADER = struct.Struct("<4sBBHHHIQI")
MAGIC = b"IBVF"
VERSION = 1
CHUNK_BYTES = 60_000
FLAG_COLOUR = 0x01
FLAG_RAW = 0x02
RESTART_GAP = 1000  # frames: a number this far below the newest means the sender restarted


class BadDatagramError(ValueError):
    """A datagram that is not a valid frame chunk."""


@dataclass(frozen=True)
class ChunkHeader:
    flags: int
    chunk_index: int
    chunk_count: int
    width: int
    frame_number: int
    capture_time_us: int
    payload_size: int


@dataclass(frozen=True)
class EncodedFrame:
    """A complete frame's payload (a JPEG, or raw rows ``raw_width`` px wide when that is > 0)
    with its frame number and capture time (us, autopilot clock)."""

    payload: bytes
    frame_number: int
    capture_time_us: int
    colour: bool
    raw_width: int = 0


def parse_datagram(data: bytes) -> tuple[ChunkHeader, bytes]:
    """Split one datagram into its header and payload slice; raises :class:`BadDatagramError`."""
    if len(data) < HEADER.size:
        raise BadDatagramError(f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, flags, index, count, width, number, time_us, size = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadDatagramError(f"bad magic {magic!r}")
    if version != VERSION:
        raise BadDatagramError(f"unsupported version {version}")
    if count < 1 or index >= count:
        raise BadDatagramError(f"chunk {index} of {count}")
    payload = data[HEADER.size :]
    # The document fixes 60000-byte chunks; any equal split is accepted (the total is
    # checked on reassembly) so that a sender with another chunk size still works.
    if not payload or len(payload) > size or count > size:
        raise BadDatagramError(
            f"chunk {index}/{count} carries {len(payload)} bytes of a {size}-byte frame"
        )
    if flags & FLAG_RAW and width == 0:
        raise BadDatagramError("raw frame chunk without a width")
    return ChunkHeader(flags, index, count, width, number, time_us, size), payload


def pack_frame(
    payload: bytes,
    frame_number: int,
    capture_time_us: int,
    colour: bool = False,
    raw_width: int = 0,
) -> list[bytes]:
    """Datagrams of one frame (a JPEG, or raw rows ``raw_width`` px wide), as the SITL sends
    them (used by tests and tools)."""
    count = max(1, -(-len(payload) // CHUNK_BYTES))
    flags = (FLAG_COLOUR if colour else 0) | (FLAG_RAW if raw_width else 0)
    size = len(payload)
    return [
        HEADER.pack(MAGIC, VERSION, flags, k, count, raw_width, frame_number, capture_time_us, size)
        + payload[k * CHUNK_BYTES : (k + 1) * CHUNK_BYTES]
        for k in range(count)
    ]


@dataclass
class _Partial:
    header: ChunkHeader
    chunks: dict[int, bytes] = field(default_factory=dict)


class FrameReassembler:
    """Reassembles chunks by frame number; completes each frame at most once.

    A frame older than the newest complete one is stale and dropped (unless it is more than
    ``RESTART_GAP`` frames older: then the sender has restarted and the count starts over);
    when a chunk of a newer frame arrives, incomplete older frames are abandoned (they would
    be stale once complete).
    ``bad`` counts rejected datagrams, ``dropped`` incomplete or stale frames.
    """

    def __init__(self) -> None:
        self._partial: dict[int, _Partial] = {}
        self._newest_complete = -1
        self.bad = 0
        self.dropped = 0

    def feed(self, data: bytes) -> EncodedFrame | None:
        """Add one datagram; returns the frame it completes, if any."""
        try:
            header, payload = parse_datagram(data)
        except BadDatagramError:
            self.bad += 1
            return None
        number = header.frame_number
        if number < self._newest_complete - RESTART_GAP:
            # Far behind: the sender restarted its numbering, not a late chunk.
            self._partial.clear()
            self._newest_complete = -1
        if number <= self._newest_complete:
            return None  # duplicate or late chunk of a frame already delivered or abandoned
        for old in [k for k in self._partial if k < number]:
            del self._partial[old]
            self.dropped += 1
        partial = self._partial.setdefault(number, _Partial(header))
        if (
            partial.header.payload_size != header.payload_size
            or partial.header.chunk_count != header.chunk_count
            or partial.header.flags != header.flags
            or partial.header.width != header.width
        ):
            self.bad += 1
            return None
        partial.chunks[header.chunk_index] = payload
        if len(partial.chunks) < header.chunk_count:
            return None
        del self._partial[number]
        self._newest_complete = number
        payload = b"".join(partial.chunks[k] for k in range(header.chunk_count))
        if len(payload) != header.payload_size:
            self.bad += 1
            self.dropped += 1
            return None
        colour = bool(header.flags & FLAG_COLOUR)
        raw_width = header.width if header.flags & FLAG_RAW else 0
        return EncodedFrame(payload, number, header.capture_time_us, colour, raw_width)
