"""The SITL's camera: pinhole projection, rendering, and the frame streams to the companion.

Modules, one job each:

- :mod:`sitl.camera.pinhole`: pure projection math (NED -> FRD camera -> pixels).
- :mod:`sitl.camera.texture`: the seeded ground texture and its mip levels.
- :mod:`sitl.camera.render`: :class:`~sitl.camera.render.CameraRenderer`, the true image.
- :mod:`sitl.camera.protocol`: the frame wire format of ``docs/frame-protocol.md``.
- :mod:`sitl.camera.stream`: the JPEG-over-UDP streamer and the MPEG-TS streamer.
- :mod:`sitl.camera.info`: facts for CAMERA_INFORMATION / VIDEO_STREAM_INFORMATION.
- :mod:`sitl.camera.clock`: the capture schedule at the profile's frame rate.
- :mod:`sitl.camera.camera`: optional glue, schedule + render + stream in one call per step.
"""
