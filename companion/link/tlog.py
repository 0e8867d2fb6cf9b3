"""MAVLink telemetry log (.tlog): each message preceded by its 8-byte big-endian UNIX time (us).

That is how ``mavutil`` and MAVProxy write them, so ``mavlogdump.py`` and
``mavutil.mavlink_connection(path)`` read the file back. Both directions are logged. The
timestamps are wall-clock (the format's convention); the autopilot's clock is inside the
messages. Writes go to a buffered file (memory copies, no syscall per message); the link
flushes it about once a second, so the event loop never waits on the disk for long.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends raw MAVLink messages to a .tlog file."""

    def __init__(self, path: str | Path, buffer_bytes: int = 1 << 16) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "ab", buffering=buffer_bytes)  # noqa: SIM115
        self.messages = 0

    def write(self, msgbuf: bytes, unix_s: float | None = None) -> None:
        """Log one packed message (``msg.get_msgbuf()``) at ``unix_s`` (default: now)."""
        if self._file is None:
            return
        usec = int((time.time() if unix_s is None else unix_s) * 1e6)
        self._file.write(_STAMP.pack(usec) + bytes(msgbuf))
        self.messages += 1

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
