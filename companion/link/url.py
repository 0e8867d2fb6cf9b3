"""Connection URLs of the vehicle link, in MAVSDK's style.

- ``udpin://HOST:PORT``: bind HOST:PORT and reply to whoever sends from the autopilot
  (PX4's API link sends to 127.0.0.1:14540);
- ``udpout://HOST:PORT``: bind an ephemeral port and send to HOST:PORT (PX4 listens on 14580
  and replies to the sender);
- ``serial:///dev/ttyAMA0:921600`` or plain ``/dev/ttyAMA0:921600``: a serial device and its
  baud rate (bits/s); without ``:BAUD`` the default of 57600 (the usual telemetry radio) is used;
- ``tcp://HOST:PORT`` (or MAVSDK's ``tcpout://HOST:PORT``): a TCP client of an autopilot that
  serves MAVLink on a TCP port (ArduPilot SITL's SERIAL0 on 5760, MAVProxy's ``--out
  tcpin:...``); a byte stream like serial, reconnected when it drops
  (:class:`companion.link.transport.TcpTransport`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from companion.link.errors import LinkConfigError

DEFAULT_BAUD = 57600


@dataclass(frozen=True)
class UdpUrl:
    """A UDP endpoint; ``listen`` True for ``udpin`` (bind host:port), False for ``udpout``."""

    listen: bool
    host: str
    port: int

    def __str__(self) -> str:
        return f"{'udpin' if self.listen else 'udpout'}://{self.host}:{self.port}"


@dataclass(frozen=True)
class SerialUrl:
    """A serial device path and its baud rate (bits/s)."""

    device: str
    baud: int

    def __str__(self) -> str:
        return f"serial://{self.device}:{self.baud}"


@dataclass(frozen=True)
class TcpUrl:
    """A TCP server to connect to (the autopilot listens, the companion is the client)."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"tcp://{self.host}:{self.port}"


LinkUrl = UdpUrl | SerialUrl | TcpUrl


def _host_port(text: str, url: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkConfigError(f"link url '{url}': expected HOST:PORT after the scheme")
    return host, int(port)


def _serial(path: str, url: str) -> SerialUrl:
    device, sep, baud = path.rpartition(":")
    if not sep:
        device, baud = path, ""
    if not device.startswith("/"):
        raise LinkConfigError(f"link url '{url}': serial device must be an absolute path")
    if baud and not baud.isdigit():
        raise LinkConfigError(f"link url '{url}': baud rate '{baud}' is not a number")
    return SerialUrl(device, int(baud) if baud else DEFAULT_BAUD)


def parse_url(url: str) -> LinkUrl:
    """Parse a link URL (see the module docstring); raise :class:`LinkConfigError` if malformed."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        if url.startswith("/"):
            return _serial(url, url)
        raise LinkConfigError(
            f"link url '{url}': expected udpin://, udpout://, tcp://, serial:// or a /dev path"
        )
    if scheme in ("udpin", "udpout"):
        host, port = _host_port(rest, url)
        return UdpUrl(scheme == "udpin", host, port)
    if scheme in ("tcp", "tcpout"):
        return TcpUrl(*_host_port(rest, url))
    if scheme == "serial":
        return _serial(rest, url)
    raise LinkConfigError(
        f"link url '{url}': unknown scheme '{scheme}' (udpin, udpout, tcp, serial)"
    )


def offset_port(url: LinkUrl, n: int) -> LinkUrl:
    """The URL with its UDP or TCP port moved by ``n`` (``--instance N``, the bundled SITL's
    convention); serial URLs are unchanged."""
    if isinstance(url, UdpUrl | TcpUrl):
        port = url.port + n
        if not 0 < port < 65536:
            raise LinkConfigError(f"link url '{url}': instance offset {n} gives port {port}")
        return replace(url, port=port)
    return url
