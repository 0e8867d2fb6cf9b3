"""What the SITL camera tells a ground station: facts for CAMERA_INFORMATION and
VIDEO_STREAM_INFORMATION (the MAVLink camera component 100, MAV_TYPE_CAMERA, is the lead's).

No MAVLink here: plain numbers and strings, with the MAVLink enum values written out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.camera.pinhole import intrinsics
from sitl.camera.stream import with_port_offset
from sitl.config import CameraConfig

VENDOR = "ibvs-sitl"
MODEL = "pinhole-sim"
FIRMWARE_VERSION = 1
CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM = 256
VIDEO_STREAM_TYPE_RTPUDP = 1  # closest standard type for the JPEG-over-UDP stream
VIDEO_STREAM_TYPE_MPEG_TS = 3
VIDEO_STREAM_ENCODING_UNKNOWN = 0  # neither JPEG nor mp4v has a MAVLink encoding value


@dataclass(frozen=True)
class StreamFacts:
    """One VIDEO_STREAM_INFORMATION: ``uri`` to open, ``type`` a VIDEO_STREAM_TYPE value."""

    stream_id: int
    name: str
    uri: str
    type: int
    encoding: int
    frame_rate_hz: float
    resolution: tuple[int, int]  # (width, height) px
    hfov_deg: float


@dataclass(frozen=True)
class CameraFacts:
    """CAMERA_INFORMATION facts.

    ``resolution``: streamed (binned) (width, height) px; ``sensor_size_mm``: (h, v) of the
    whole sensor, mm; ``focal_length_mm``: lambda in mm; ``uris``: every stream's URI, the JPEG
    stream (``ibvf+udp://host:port``, docs/frame-protocol.md) first.
    """

    vendor: str
    model: str
    firmware_version: int
    resolution: tuple[int, int]
    focal_length_mm: float
    sensor_size_mm: tuple[float, float]
    frame_rate_hz: float
    flags: int
    uris: list[str]
    streams: tuple[StreamFacts, ...]


def camera_facts(cam: CameraConfig, port_offset: int) -> CameraFacts:
    """Facts of the camera ``cam`` whose stream ports are shifted by ``port_offset``."""
    fx, _, _, width, height = intrinsics(cam)
    hfov = math.degrees(2 * math.atan(width / (2 * fx)))
    common = dict(
        encoding=VIDEO_STREAM_ENCODING_UNKNOWN,
        frame_rate_hz=cam.frame_rate_hz,
        resolution=(width, height),
        hfov_deg=hfov,
    )
    streams = [
        StreamFacts(
            stream_id=1,
            name=f"{cam.encoding}-udp",
            uri=f"ibvf+udp://{cam.frame_host}:{cam.frame_port + port_offset}",
            type=VIDEO_STREAM_TYPE_RTPUDP,
            **common,
        )
    ]
    if cam.mpegts_url is not None:
        streams.append(
            StreamFacts(
                stream_id=2,
                name="mpegts-udp",
                uri=with_port_offset(cam.mpegts_url, port_offset),
                type=VIDEO_STREAM_TYPE_MPEG_TS,
                **common,
            )
        )
    return CameraFacts(
        vendor=VENDOR,
        model=MODEL,
        firmware_version=FIRMWARE_VERSION,
        resolution=(width, height),
        focal_length_mm=cam.focal_length_m * 1e3,
        sensor_size_mm=(
            cam.sensor_px[0] * cam.pixel_size_m * 1e3,
            cam.sensor_px[1] * cam.pixel_size_m * 1e3,
        ),
        frame_rate_hz=cam.frame_rate_hz,
        flags=CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM,
        uris=[s.uri for s in streams],
        streams=tuple(streams),
    )
