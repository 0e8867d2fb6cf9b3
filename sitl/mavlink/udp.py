"""One MAVLink link over UDP, the way PX4 runs its `mavlink` instances.

The socket is bound to a local port and sends to a fixed remote (``127.0.0.1:14540`` for the
API link) and also to every peer that has sent it a datagram recently, as PX4 replies to its
partner's address. Each received datagram is parsed on its own: a truncated or corrupt one
cannot poison the parser for the next.
"""

from __future__ import annotations

import errno
import socket
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

PEER_TIMEOUT_S = 10.0
MAX_DATAGRAMS_PER_POLL = 256


def parse_host_port(text: str) -> tuple[str, int]:
    """``"127.0.0.1:14540"`` -> ``("127.0.0.1", 14540)``; raise ValueError naming the text."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"'{text}' is not HOST:PORT")
    return host, int(port)


class _Sink:
    """File-like object pymavlink writes packed messages to; forwards to the link."""

    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link.send_raw(buf)


@dataclass
class LinkCounters:
    """What a link received and what it refused, for tests and the operator."""

    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    send_errors: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)

    def refused(self, reason: str) -> None:
        """One message (or what the parser could not frame) refused for ``reason``."""
        self.bad_data += 1
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1

    def parse(self, rx: Any, data: bytes) -> list[mavlink.MAVLink_message]:
        """The good messages of ``data`` through the parser ``rx``; the rest counted."""
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink can raise on pathological input
            self.refused(f"parser: {type(exc).__name__}")
            return []
        good = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                reason = str(getattr(msg, "reason", "bad data"))
                if "signature" in reason.lower():
                    self.bad_signature += 1
                self.refused(reason.split(" in msgID")[0][:40])
                continue
            self.messages += 1
            good.append(msg)
        return good


class UdpLink:
    """A MAVLink 2 link on a UDP socket; ``tx(component)`` gives a sender for a component."""

    def __init__(self, name: str, local_port: int, remote: tuple[str, int], system_id: int) -> None:
        self.name = name
        self.remote = remote
        self.system_id = system_id
        self.counters = LinkCounters()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            self._sock.bind(("0.0.0.0", local_port))
        except OSError as exc:
            self._sock.close()
            raise OSError(
                exc.errno, f"{name} link: cannot bind UDP port {local_port}: {exc.strerror}"
            ) from None
        self._sock.setblocking(False)
        self.local_port = self._sock.getsockname()[1]
        self._peers: dict[tuple[str, int], float] = {}
        self._rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self._rx.robust_parsing = True
        self._senders: dict[int, mavlink.MAVLink] = {}
        self._signing_key: bytes | None = None
        # A simulated link cut (a test hook): while muted, nothing is sent and input is dropped.
        self.muted = False

    def fileno(self) -> int:
        return self._sock.fileno()

    def tx(self, component: int) -> mavlink.MAVLink:
        """The pymavlink encoder for messages from ``component`` of this system on this link."""
        mav = self._senders.get(component)
        if mav is None:
            mav = mavlink.MAVLink(_Sink(self), srcSystem=self.system_id, srcComponent=component)
            if self._signing_key is not None:
                self._sign(mav)
            self._senders[component] = mav
        return mav

    def enable_signing(self, key: bytes, link_id: int) -> None:
        """Sign what we send and drop unsigned or badly signed input (HEARTBEAT excepted)."""
        self._signing_key = key
        self._link_id = link_id
        self._sign(self._rx)
        self._rx.signing.sign_outgoing = False
        self._rx.signing.allow_unsigned_callback = lambda _mav, msg_id: (
            msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT
        )
        for mav in self._senders.values():
            self._sign(mav)

    def _sign(self, mav: mavlink.MAVLink) -> None:
        mav.signing.secret_key = self._signing_key
        mav.signing.link_id = self._link_id
        mav.signing.sign_outgoing = True
        # MAVLink signing timestamps count 10 us units since 2015-01-01.
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)

    def send_raw(self, buf: bytes) -> None:
        if self.muted:
            return
        now = time.monotonic()
        targets = {self.remote}
        for peer, seen in list(self._peers.items()):
            if now - seen < PEER_TIMEOUT_S:
                targets.add(peer)
            else:
                del self._peers[peer]
        for addr in targets:
            try:
                self._sock.sendto(buf, addr)
            except OSError as exc:
                # Nobody listening yet (ECONNREFUSED from an earlier ICMP), or a full buffer:
                # telemetry is best effort, exactly like PX4's.
                if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                    self.counters.send_errors += 1

    def poll(self) -> list[mavlink.MAVLink_message]:
        """Read every waiting datagram (bounded) and return the valid messages in order."""
        out: list[mavlink.MAVLink_message] = []
        rx = self._rx
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError:
                # ECONNREFUSED surfaces here on Linux after sending to a closed port.
                continue
            self.counters.datagrams += 1
            if self.muted:
                self.counters.by_reason["link cut"] = self.counters.by_reason.get("link cut", 0) + 1
                continue
            self._peers[addr] = time.monotonic()
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink.HEADER_LEN_V1 + 2
            out.extend(self.counters.parse(rx, data))
        return out

    def close(self) -> None:
        self._sock.close()
