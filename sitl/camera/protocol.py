"""The frame wire format of ``docs/frame-protocol.md``: encoding, and a reference decoder.

Every datagram is a 28-byte little-endian header (``<4sBBHHHIQI``: magic ``IBVF``, version 1,
flags, chunk_index, chunk_count, width, frame_number, capture_time_us, payload_size) and a
slice of the frame's payload: a JPEG, or (flag ``FLAG_RAW``) the raw rows of a ``width``-pixel
wide image. The SITL only sends; the decoder here is the SITL-side reference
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
FLAG_RAW = 0x02
CHUNK_SIZE = 60_000
# Largest UDP payload over IPv4: 65535 - 20 (IP) - 8 (UDP).
MAX_DATAGRAM = 65_507
MAX_CHUNKS = 0xFFFF


def encode_frame_datagrams(
    frame_number: int,
    capture_time_us: int,
    payload: bytes,
    colour: bool = False,
    chunk_size: int = CHUNK_SIZE,
    raw_width: int = 0,
) -> list[bytes]:
    """Split one frame into datagrams, each ``HEADER`` + at most ``chunk_size`` bytes.

    ``payload``: a JPEG, or with ``raw_width`` > 0 the image's rows, ``raw_width`` pixels of
    1 (grey) or 3 (``colour``, BGR) bytes each. ``capture_time_us``: exposure time on the
    autopilot's clock (us since boot, sim time). A frame that fits in one chunk is one
    datagram. Raises ValueError if a datagram would exceed the UDP limit, the frame needs
    more than 65535 chunks or a raw payload is not whole rows.
    """
    if not 0 < chunk_size <= MAX_DATAGRAM - HEADER.size:
        raise ValueError(f"chunk_size must be in 1..{MAX_DATAGRAM - HEADER.size}")
    if not payload:
        raise ValueError("empty frame")
    count = math.ceil(len(payload) / chunk_size)
    if count > MAX_CHUNKS:
        raise ValueError(f"frame of {len(payload)} bytes needs {count} chunks (max {MAX_CHUNKS})")
    if not 0 <= raw_width <= 0xFFFF:
        raise ValueError(f"raw width {raw_width} does not fit the header")
    row_bytes = raw_width * (3 if colour else 1)
    if raw_width and len(payload) % row_bytes:
        raise ValueError(f"{len(payload)} bytes are not whole rows of {raw_width} px")
    flags = (FLAG_COLOUR if colour else 0) | (FLAG_RAW if raw_width else 0)
    view = memoryview(payload)
    return [
        HEADER.pack(
            MAGIC,
            VERSION,
            flags,
            k,
            count,
            raw_width,
            frame_number & 0xFFFFFFFF,
            capture_time_us,
            len(payload),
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
    raw_width: int  # 0: the payload is a JPEG
    data: bytes


@dataclass(frozen=True)
class Frame:
    """One reassembled frame: the payload (JPEG, or raw rows when ``raw_width`` > 0) and the
    header's facts."""

    frame_number: int
    capture_time_us: int
    colour: bool
    payload: bytes
    raw_width: int = 0


def parse_datagram(datagram: bytes) -> Chunk:
    """Parse one datagram; raise ValueError if it is not a version-1 frame chunk."""
    if len(datagram) < HEADER.size:
        raise ValueError(f"datagram of {len(datagram)} bytes is shorter than the header")
    magic, version, flags, index, count, width, number, t_us, size = HEADER.unpack_from(datagram)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a frame datagram (magic {magic!r}, version {version})")
    if count == 0 or index >= count:
        raise ValueError(f"chunk index {index} out of count {count}")
    raw_width = width if flags & FLAG_RAW else 0
    return Chunk(
        number,
        t_us,
        index,
        count,
        size,
        bool(flags & FLAG_COLOUR),
        raw_width,
        datagram[HEADER.size :],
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
        payload = b"".join(entry.parts[k] for k in range(chunk.chunk_count))
        if len(payload) != chunk.payload_size:
            self.frames_dropped += 1
            return None
        self._newest_complete = chunk.frame_number
        for stale in [n for n in self._partial if n < chunk.frame_number]:
            del self._partial[stale]
            self.frames_dropped += 1
        return Frame(
            chunk.frame_number, chunk.capture_time_us, chunk.colour, payload, chunk.raw_width
        )
