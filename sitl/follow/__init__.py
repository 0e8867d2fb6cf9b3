"""``sitl camera``: the SITL's camera for another simulator, following its truth over MAVLink.

Modules, one job each:

- :mod:`sitl.follow.truth`: pure decoding of HIL_STATE_QUATERNION / SIM_STATE into local NED
  samples, and their interpolation.
- :mod:`sitl.follow.source`: which messages are the truth, how SIM_STATE is stamped, what is
  requested; the vehicle's armed / mode / landed status.
- :mod:`sitl.follow.link`: a MAVLink UDP link from a ``udpin://`` / ``udpout://`` URL.
- :mod:`sitl.follow.follower`: the loop: frames on the autopilot's clock, the truth log.
- :mod:`sitl.follow.cli`: the command line (``sitl camera``, docs/camera-follow.md).
"""
