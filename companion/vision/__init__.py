"""Vision: camera frames and attitude history -> feature vector s (docs/model.md section 3).

Modules, one job each: ``config`` (profile sections), ``frame`` (Frame, source interface),
``frame_protocol``/``sitl_source``/``video_source``/``sources`` (frame sources), ``detector``
(blob centres), ``camera`` (pixels -> image plane), ``geometry`` (rotations), ``attitude``
(attitude at the capture time), ``moments`` (s), ``pipeline`` (per frame),
``features_cli`` (``companion features``), ``annotate`` and ``synthetic`` (drawing).
Importing the package imports nothing heavy; import the modules you need.
"""
