"""Build the frame source a profile names (``vision.source``)."""

from __future__ import annotations

from collections.abc import Callable

from companion.vision.config import CameraModel, VisionConfig
from companion.vision.sitl_source import SitlUdpFrameSource
from companion.vision.video_source import VideoCaptureSource


def make_frame_source(
    vision: VisionConfig, camera: CameraModel, clock_us: Callable[[], int], decode: bool = True
) -> SitlUdpFrameSource | VideoCaptureSource:
    """An unopened source: ``async with make_frame_source(...) as frames: ...``.

    ``clock_us`` (thread-safe, us on the autopilot's clock) times the arrival of frames that
    carry no capture time of their own (``video``); the SITL's frames carry theirs.
    ``decode`` False lets a source that receives encoded frames (``sitl_udp``) yield them
    encoded (:class:`~companion.vision.frame.WireFrame`); ``video`` frames come decoded.
    """
    src = vision.source
    color = vision.detector.polarity == "color"
    if src.kind == "sitl_udp":
        return SitlUdpFrameSource(
            src.host, src.port, camera.sensor_px, src.timeout_s, color, decode=decode
        )
    assert src.uri is not None  # checked by SourceConfig
    return VideoCaptureSource(
        src.uri,
        clock_us,
        camera.sensor_px,
        timeout_s=src.timeout_s,
        capture_latency_s=src.capture_latency_s,
        timestamps=src.timestamps,
        realtime=src.realtime,
        color=color,
    )
