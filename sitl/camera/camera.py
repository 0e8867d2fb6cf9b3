"""The whole SITL camera behind one call per sim step: schedule, render, stream.

:class:`SimCamera` is optional glue for the sim loop; every piece it uses is public on its
own (:class:`~sitl.camera.render.CameraRenderer`, :class:`~sitl.camera.stream.FrameStreamer`,
:class:`~sitl.camera.stream.MpegTsStreamer`, :class:`~sitl.camera.clock.FrameClock`).
"""

from __future__ import annotations

from collections.abc import Sequence

from sitl.camera.clock import FrameClock
from sitl.camera.render import CameraRenderer, RenderedFrame
from sitl.camera.stream import FrameStreamer, MpegTsStreamer
from sitl.config import CameraConfig, TargetConfig


class SimCamera:
    """Renders at ``cam.frame_rate_hz`` and streams JPEG (and MPEG-TS if configured).

    ``port_offset`` (the ``--instance`` number) shifts the JPEG and MPEG-TS ports.
    """

    def __init__(
        self, cam: CameraConfig, target: TargetConfig, port_offset: int = 0, t0: float = 0.0
    ) -> None:
        self.renderer = CameraRenderer(cam, target)
        self.clock = FrameClock(cam.frame_rate_hz, t0)
        self.streamer = FrameStreamer(cam, port_offset)
        try:
            self.mpegts = MpegTsStreamer.from_config(cam, port_offset)
        except Exception:
            self.streamer.close()
            raise

    def set_hidden(self, hidden: bool) -> None:
        """Hide (True) or show the target from now on."""
        self.renderer.set_hidden(hidden)

    def step(
        self, t: float, position_ned: Sequence[float], q_body_to_ned: Sequence[float]
    ) -> RenderedFrame | None:
        """Call once per sim step at sim time ``t`` (s) with the true pose (NED m, q body->NED).

        When a frame is due it is rendered from this pose and stamped ``t`` (the time of the
        pose it shows, within one sim step of the nominal schedule) and returned, for the
        truth log; queued frames whose latency has passed are sent either way.
        """
        frame = None
        if self.clock.due(t) is not None:
            frame = self.renderer.render(t, position_ned, q_body_to_ned)
            self.streamer.submit(t, frame)
            if self.mpegts is not None:
                self.mpegts.write(frame.image)
        self.streamer.poll(t)
        return frame

    def close(self) -> None:
        """Close the sockets and the MPEG-TS writer."""
        self.streamer.close()
        if self.mpegts is not None:
            self.mpegts.close()
