"""The frame wire format of ``docs/frame-protocol.md``: encoding, and a reference decoder.

Every datagram is a 28-byte little-endian header (``<4sBBHHHIQI``: magic ``IBVF``, version 1,
flags, chunk_index, chunk_count, reserved, frame_number, capture_time_us, payload_size) and a
slice of the frame's JPEG. The SITL only sends; the decoder here is the SITL-side reference
used by the tests and tools (the companion has its own, sharing no code).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

HEADER = struct.Struct("<4sBBHHHIQI")
MAGIC = b"IBVF"
VERSION = 1
FLAG_COLOUR = 0x01
CHUNK_SIZE = 60_000
# Largest UDP payload over IPv4: 65535 - 20 (IP) - 8 (UDP).
MAX_DATAGRAM = 65_507
MAX_CHUNKS = 0xFFFF


def encode_frame_datagrams(
    frame_number: int,
    capture_time_us: int,
    jpeg: bytes,
    colour: bool = False,
    chunk_size: int = CHUNK_SIZE,
) -> list[bytes]:
    """Split one JPEG frame into datagrams, each ``HEADER`` + at most ``chunk_size`` bytes.

    ``capture_time_us``: exposure time on the autopilot's clock (us since boot, sim time).
    A frame that fits in one chunk is one datagram. Raises ValueError if a datagram would
    exceed the UDP limit or the frame needs more than 65535 chunks.
    """
    if not 0 < chunk_size <= MAX_DATAGRAM - HEADER.size:
        raise ValueError(f"chunk_size must be in 1..{MAX_DATAGRAM - HEADER.size}")
    if not jpeg:
        raise ValueError("empty frame")
    count = math.ceil(len(jpeg) / chunk_size)
    if count > MAX_CHUNKS:
        raise ValueError(f"frame of {len(jpeg)} bytes needs {count} chunks (max {MAX_CHUNKS})")
    flags = FLAG_COLOUR if colour else 0
    view = memoryview(jpeg)
    return [
        HEADER.pack(
            MAGIC,
            VERSION,
            flags,
            k,
            count,
            0,
            frame_number & 0xFFFFFFFF,
            capture_time_us,
            len(jpeg),
        )
        + view[k * chunk_size : (k + 1) * chunk_size]
        for k in range(count)
    ]


@dataclass(frozen=True)
class Chunk:
    """One parsed datagram."""

    frame_number: int
    capture_time_us: int
    chunk_index: int
    chunk_count: int
    payload_size: int
    colour: bool
    data: bytes


@dataclass(frozen=True)
class Frame:
    """One reassembled frame: the JPEG bytes and the header's facts."""

    frame_number: int
    capture_time_us: int
    colour: bool
    jpeg: bytes


def parse_datagram(datagram: bytes) -> Chunk:
    """Parse one datagram; raise ValueError if it is not a version-1 frame chunk."""
    if len(datagram) < HEADER.size:
        raise ValueError(f"datagram of {len(datagram)} bytes is shorter than the header")
    magic, version, flags, index, count, _, number, t_us, size = HEADER.unpack_from(datagram)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a frame datagram (magic {magic!r}, version {version})")
    if count == 0 or index >= count:
        raise ValueError(f"chunk index {index} out of count {count}")
    return Chunk(
        number, t_us, index, count, size, bool(flags & FLAG_COLOUR), datagram[HEADER.size :]
    )


@dataclass
class _Partial:
    chunk: Chunk
    parts: dict[int, bytes] = field(default_factory=dict)


class FrameAssembler:
    """Reassembles frames from chunks in any order; a frame with a missing chunk never appears.

    A complete frame makes every older incomplete one stale (discarded). ``frames_dropped``
    counts incomplete frames discarded that way.
    """

    def __init__(self) -> None:
        self._partial: dict[int, _Partial] = {}
        self._newest_complete = -1
        self.frames_dropped = 0

    def add(self, datagram: bytes) -> Frame | None:
        """Feed one datagram; return the frame it completes, else None."""
        chunk = parse_datagram(datagram)
        if chunk.frame_number <= self._newest_complete:
            return None  # late chunk of a frame already shown or already stale
        entry = self._partial.setdefault(chunk.frame_number, _Partial(chunk))
        entry.parts[chunk.chunk_index] = chunk.data
        if len(entry.parts) < chunk.chunk_count:
            return None
        del self._partial[chunk.frame_number]
        jpeg = b"".join(entry.parts[k] for k in range(chunk.chunk_count))
        if len(jpeg) != chunk.payload_size:
            self.frames_dropped += 1
            return None
        self._newest_complete = chunk.frame_number
        for stale in [n for n in self._partial if n < chunk.frame_number]:
            del self._partial[stale]
            self.frames_dropped += 1
        return Frame(chunk.frame_number, chunk.capture_time_us, chunk.colour, jpeg)
