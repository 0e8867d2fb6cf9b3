"""A UDP relay between the autopilot and MAVSDK that records every packet in a .tlog.

MAVSDK 4 owns its socket inside its C library, so the mavsdk backend cannot see the bytes of
its link. With ``link.tlog_path`` set it puts this relay in the path instead:

    autopilot  <->  [autopilot side: the profile's URL]  relay  [127.0.0.1:P]  <->  MAVSDK

MAVSDK connects with ``udpout://127.0.0.1:P`` (the relay's MAVSDK side, an ephemeral port), so
no port has to be guessed free. The autopilot side does what the profile's URL says:
``udpin://HOST:PORT`` binds it and replies to whoever sent last (the autopilot),
``udpout://HOST:PORT`` sends there from an ephemeral port. Datagrams arriving before their
destination is known (MAVSDK's first, or the autopilot's under ``udpin``) are dropped and
counted, as a direct socket would have lost them too.

Each datagram is split into its MAVLink packets (:func:`split_packets`) and each packet logged
with the wall time of its arrival (the .tlog convention: :class:`TlogWriter`), so
``mavutil.mavlink_connection(path)`` reads both directions back. The relay reads through
asyncio datagram protocols (callbacks: nothing blocks, nothing waits on a read); its owner
calls :meth:`UdpTlogRelay.close`, which closes both sockets and flushes and closes the log.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from typing import Any

from companion.link.tlog import TlogWriter
from companion.link.url import UdpUrl

log = logging.getLogger("companion.link.relay")

_V1_STX = 0xFE
_V2_STX = 0xFD
_V1_OVERHEAD = 8  # STX, len, seq, sysid, compid, msgid + 2 CRC bytes
_V2_OVERHEAD = 12  # STX, len, incompat, compat, seq, sysid, compid, msgid x3 + 2 CRC bytes
_V2_SIGNATURE = 13
_V2_SIGNED = 0x01  # incompat_flags bit: a signature follows the CRC


def split_packets(datagram: bytes) -> tuple[list[bytes], int]:
    """The whole MAVLink v1/v2 frames in ``datagram``, and the count of bytes that were not.

    Only the framing is checked (start byte, length, signature flag), not the CRC: the log
    keeps what went over the wire, and its readers check CRCs themselves. A truncated last
    frame counts as skipped bytes.
    """
    packets: list[bytes] = []
    skipped = 0
    i = 0
    n = len(datagram)
    while i < n:
        stx = datagram[i]
        if stx not in (_V1_STX, _V2_STX) or i + 1 >= n:
            skipped += 1
            i += 1
            continue
        payload = datagram[i + 1]
        if stx == _V1_STX:
            size = _V1_OVERHEAD + payload
        else:
            if i + 2 >= n:
                skipped += n - i
                break
            signed = datagram[i + 2] & _V2_SIGNED
            size = _V2_OVERHEAD + payload + (_V2_SIGNATURE if signed else 0)
        if i + size > n:
            skipped += n - i
            break
        packets.append(datagram[i : i + size])
        i += size
    return packets, skipped


@dataclass
class RelayCounters:
    """What passed (datagrams, packets per direction) and what could not."""

    to_mavsdk: int = 0  # datagrams from the autopilot forwarded to MAVSDK
    to_autopilot: int = 0  # datagrams from MAVSDK forwarded to the autopilot
    dropped: dict[str, int] = field(default_factory=dict)
    skipped_bytes: int = 0  # bytes of datagrams that were no MAVLink frame (not logged)

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1


class _Side(asyncio.DatagramProtocol):
    """One socket of the relay; hands every datagram to the relay with its source address."""

    def __init__(self, on_datagram: Any) -> None:
        self._on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and the like: the peer is gone for now, the relay stays.
        log.debug("relay socket error: %r", exc)


class UdpTlogRelay:
    """Forwards datagrams between the autopilot (``autopilot_url``) and MAVSDK, logging both.

    Use: ``await relay.start()``, give MAVSDK :attr:`mavsdk_url`, ``relay.flush()`` now and
    then (the owner's task), ``relay.close()`` at the end (idempotent).
    """

    def __init__(self, autopilot_url: UdpUrl, tlog: TlogWriter) -> None:
        self.autopilot_url = autopilot_url
        self.tlog = tlog
        self.counters = RelayCounters()
        self._autopilot: _Side | None = None
        self._mavsdk: _Side | None = None
        # Under udpout the autopilot's address is the URL's; under udpin it is learnt.
        self._autopilot_addr: tuple[str, int] | None = (
            None if autopilot_url.listen else (autopilot_url.host, autopilot_url.port)
        )
        self._mavsdk_addr: tuple[str, int] | None = None
        self.mavsdk_port: int | None = None

    @property
    def mavsdk_url(self) -> str:
        """Where MAVSDK must connect: ``udpout://127.0.0.1:P`` (after :meth:`start`)."""
        if self.mavsdk_port is None:
            raise RuntimeError("relay not started")
        return f"udpout://127.0.0.1:{self.mavsdk_port}"

    async def start(self) -> None:
        """Open both sockets; OSError (port in use, bad host) propagates to the caller."""
        loop = asyncio.get_running_loop()
        url = self.autopilot_url
        local = (url.host, url.port) if url.listen else ("0.0.0.0", 0)
        _, self._autopilot = await loop.create_datagram_endpoint(
            lambda: _Side(self._from_autopilot), local_addr=local
        )
        try:
            transport, self._mavsdk = await loop.create_datagram_endpoint(
                lambda: _Side(self._from_mavsdk), local_addr=("127.0.0.1", 0)
            )
        except OSError:
            self.close()
            raise
        self.mavsdk_port = int(transport.get_extra_info("sockname")[1])

    def _log(self, data: bytes) -> None:
        packets, skipped = split_packets(data)
        self.counters.skipped_bytes += skipped
        for packet in packets:
            self.tlog.write(packet)

    def _from_autopilot(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.autopilot_url.listen:
            self._autopilot_addr = addr  # reply to whoever the autopilot sends from
        if self._forward(data, self._mavsdk, self._mavsdk_addr, "MAVSDK"):
            self.counters.to_mavsdk += 1

    def _from_mavsdk(self, data: bytes, addr: tuple[str, int]) -> None:
        self._mavsdk_addr = addr
        if self._forward(data, self._autopilot, self._autopilot_addr, "the autopilot"):
            self.counters.to_autopilot += 1

    def _forward(self, data: bytes, side: Any, addr: tuple[str, int] | None, to: str) -> bool:
        """Log ``data`` and send it on to ``side`` at ``addr``; False (counted) while that
        side has not been heard from yet."""
        self._log(data)
        if addr is None or side is None or side.transport is None:
            self.counters.drop(f"to {to} before it was heard")
            return False
        side.transport.sendto(data, addr)
        return True

    def flush(self) -> None:
        self.tlog.flush()

    def close(self) -> None:
        """Close both sockets, flush and close the log. Idempotent."""
        for side in (self._autopilot, self._mavsdk):
            if side is not None and side.transport is not None:
                side.transport.close()
        self._autopilot = self._mavsdk = None
        self.tlog.close()
