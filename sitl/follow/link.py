"""A MAVLink link over UDP to another simulator, from a URL: ``udpin://`` or ``udpout://``.

``udpin://HOST:PORT`` binds HOST:PORT and answers whoever sent the newest datagram (how PX4
SIH's display link and ArduPilot's ``--out udp:...`` reach a listener); ``udpout://HOST:PORT``
binds an ephemeral port and sends to HOST:PORT (for an autopilot that listens and answers its
senders). Each datagram is parsed on its own, so a corrupt one cannot poison the next; nothing
here blocks: the caller selects on :meth:`FollowLink.fileno` with a timeout.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, replace
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink

MAX_DATAGRAMS_PER_POLL = 512
RECEIVE_BUFFER_BYTES = 1 << 20


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: ``mode`` udpin (listen) or udpout (send to), host, port."""

    mode: Literal["udpin", "udpout"]
    host: str
    port: int

    def with_port_offset(self, offset: int) -> LinkUrl:
        """The URL with ``offset`` (the ``--instance`` number) added to its port."""
        port = self.port + offset
        if not 0 < port < 65536:
            raise ValueError(f"{self} + instance {offset} is not a port")
        return replace(self, port=port)

    def __str__(self) -> str:
        return f"{self.mode}://{self.host}:{self.port}"


def parse_link_url(text: str) -> LinkUrl:
    """``udpin://0.0.0.0:19410`` -> LinkUrl; raise ValueError naming ``text`` otherwise."""
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    if (
        not sep
        or scheme not in ("udpin", "udpout")
        or not colon
        or not host
        or not port.isdigit()
        or not 0 < int(port) < 65536
    ):
        raise ValueError(f"'{text}' is not udpin://HOST:PORT or udpout://HOST:PORT")
    return LinkUrl(scheme, host, int(port))  # type: ignore[arg-type]


class _Buffer:
    """File-like sink pymavlink packs into; :meth:`FollowLink.flush` sends it as one datagram."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.parts.append(bytes(buf))


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    sent: int = 0


class FollowLink:
    """One UDP socket speaking MAVLink 2 as ``system_id``/``component_id``."""

    def __init__(self, name: str, url: LinkUrl, system_id: int, component_id: int) -> None:
        self.name = name
        self.url = url
        self.stats = LinkStats()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        bind = (url.host, url.port) if url.mode == "udpin" else ("0.0.0.0", 0)
        try:
            self._sock.bind(bind)
            self.peer: tuple[str, int] | None = (
                None if url.mode == "udpin" else (socket.gethostbyname(url.host), url.port)
            )
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f"{name} link {url}: {exc.strerror}") from None
        self._sock.setblocking(False)
        self.last_rx_s: float | None = None  # local monotonic time of the newest datagram
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._out = _Buffer()
        self.mav = mavlink.MAVLink(self._out, srcSystem=system_id, srcComponent=component_id)

    def fileno(self) -> int:
        return self._sock.fileno()

    def poll(self) -> list[Any]:
        """Every message waiting (bounded per call), in order; never blocks."""
        out: list[Any] = []
        rx = self._rx
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError:  # ECONNREFUSED after a send to a closed port: not fatal
                continue
            self.stats.datagrams += 1
            self.last_rx_s = time.monotonic()
            if self.url.mode == "udpin":
                self.peer = addr
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink.HEADER_LEN_V1 + 2
            try:
                msgs = rx.parse_buffer(data) or []
            except Exception:  # pymavlink can raise on pathological input
                self.stats.bad_data += 1
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self.stats.bad_data += 1
                    continue
                self.stats.messages += 1
                out.append(msg)
        return out

    def flush(self) -> bool:
        """Send what ``mav.*_send`` packed since the last flush as ONE datagram (an autopilot
        then handles it in one loop iteration); False when there is no peer yet."""
        parts, self._out.parts = self._out.parts, []
        if not parts or self.peer is None:
            return False
        try:
            self._sock.sendto(b"".join(parts), self.peer)
        except OSError:  # nobody listening, buffer full: the caller retries later
            return False
        self.stats.sent += len(parts)
        return True

    def close(self) -> None:
        self._sock.close()
