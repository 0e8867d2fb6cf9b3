"""Profile sections of the vision pipeline: ``camera:``, ``target:`` and ``vision:``.

All pixel quantities in a profile (principal point, focal length in pixels, blob areas, ROI
margins) are in pixels of frames binned by the profile's ``camera.binning`` (the frames as
streamed), which is also the SITL's convention for ``principal_point_px``. Frames of another
binning (a full-resolution bench image, say) are handled by :mod:`companion.vision.camera`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from companion.desired import DesiredConfig, load_taught
from companion.schema import ProfileError, build, check, non_negative, positive, read_document


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera of docs/model.md section 1 (profile section ``camera``).

    ``focal_length_m`` is lambda (m). Give either ``pixel_size_m`` (m, square, unbinned) or
    ``focal_length_px`` (px at ``binning``). ``sensor_px`` is the full (unbinned) resolution
    (width, height). ``principal_point_px`` is (col, row) at ``binning``; null means the
    image centre ((W-1)/2, (H-1)/2) with pixel centres at integer coordinates.
    ``distortion`` holds OpenCV coefficients (k1, k2, p1, p2[, k3, ...]) of the normalized
    image plane (independent of binning). ``camera_to_body_rpy_rad`` is the fixed mounting
    rotation R_BC = Rz(yaw) Ry(pitch) Rx(roll) taking camera-frame vectors into FRD body; zero
    means the camera looks straight down along body z with its x axis forward.
    """

    focal_length_m: float = field(metadata=positive())
    sensor_px: tuple[int, int] = field(
        metadata=check(lambda v: v[0] > 0 and v[1] > 0, "must be two positive integers")
    )
    pixel_size_m: float | None = field(default=None, metadata=positive())
    focal_length_px: float | None = field(default=None, metadata=positive())
    binning: int = field(default=1, metadata=check(lambda v: v >= 1, "must be >= 1"))
    principal_point_px: tuple[float, float] | None = None
    distortion: tuple[float, ...] | None = field(
        default=None,
        metadata=check(lambda v: len(v) in (4, 5, 8, 12, 14), "must have 4, 5, 8, 12 or 14 values"),
    )
    camera_to_body_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if (self.pixel_size_m is None) == (self.focal_length_px is None):
            raise ProfileError("pixel_size_m", "give exactly one of it and focal_length_px")
        if self.sensor_px[0] % self.binning or self.sensor_px[1] % self.binning:
            raise ProfileError("binning", f"must divide sensor_px {list(self.sensor_px)}")

    @property
    def focal_length_px_full(self) -> float:
        """Focal length in unbinned sensor pixels."""
        if self.focal_length_px is not None:
            return self.focal_length_px * self.binning
        assert self.pixel_size_m is not None
        return self.focal_length_m / self.pixel_size_m


@dataclass(frozen=True)
class TargetModel:
    """Target points (NED, m, on the ground plane z = 0) and the disc radius drawn at each."""

    points_m: tuple[tuple[float, float, float], ...] = field(
        metadata=check(lambda v: len(v) >= 2, "needs at least 2 points")
    )
    disc_radius_m: float = field(default=0.03, metadata=positive())


@dataclass(frozen=True)
class DetectorConfig:
    """Blob detector (``vision.detector``); areas in px at ``camera.binning``.

    ``polarity``: ``bright`` or ``dark`` blobs on a greyscale image, or ``color`` for an HSV
    range (``hsv_low`` .. ``hsv_high``, OpenCV's H in 0..179) on a BGR image. ``threshold``
    is a grey level (0..255, of the inverted image for ``dark``) or null for automatic:
    halfway between the median and the peak of the searched region; a region whose peak is
    less than ``min_contrast`` grey levels above its median holds no target.
    ``expected_count`` null means one blob per target point.
    ``max_area_ratio`` rejects frames whose largest blob exceeds the smallest by more than
    that (a reflection or a merged blob); ``min_fill`` drops candidates that fill less than
    that fraction of their bounding box (a disc fills pi/4 = 0.785).
    """

    polarity: Literal["bright", "dark", "color"] = "bright"
    threshold: float | None = field(
        default=None, metadata=check(lambda v: 0 <= v <= 255, "must be in 0..255")
    )
    min_area_px: float = field(default=12.0, metadata=positive())
    max_area_px: float = field(default=5000.0, metadata=positive())
    expected_count: int | None = field(default=None, metadata=positive())
    min_contrast: float = field(default=60.0, metadata=non_negative())
    max_area_ratio: float = field(default=3.0, metadata=check(lambda v: v >= 1, "must be >= 1"))
    min_fill: float = field(default=0.5, metadata=check(lambda v: 0 <= v <= 1, "must be in [0, 1]"))
    hsv_low: tuple[int, int, int] = (0, 0, 0)
    hsv_high: tuple[int, int, int] = (179, 255, 255)

    def __post_init__(self) -> None:
        if self.max_area_px <= self.min_area_px:
            raise ProfileError("max_area_px", "must be > min_area_px")


@dataclass(frozen=True)
class RoiConfig:
    """Search windows around the last detection (``vision.roi``), px at ``camera.binning``.

    Each window is centred on a last point with half-size ``radius_scale`` * blob radius +
    ``margin_px``; any failure in a window falls back to the whole frame.
    """

    enabled: bool = True
    margin_px: float = field(default=10.0, metadata=non_negative())
    radius_scale: float = field(default=2.0, metadata=check(lambda v: v >= 1, "must be >= 1"))


@dataclass(frozen=True)
class SourceConfig:
    """Where frames come from (``vision.source``).

    ``sitl_udp``: the SITL's frame protocol (docs/frame-protocol.md) received on
    ``host:port``; its frames carry their capture time. ``video``: ``cv2.VideoCapture(uri)``
    with ``uri`` a V4L2 device index ("0") or path, an RTSP/UDP/HTTP URL or a video file;
    files are replayed at their frame rate when ``realtime``. ``timeout_s`` (s) bounds the
    wait for each frame.

    How ``video`` frames get their capture time (autopilot clock), ``timestamps``:
    ``stream`` (default): from each frame's presentation timestamp, mapped onto the autopilot
    clock by the smallest arrival - PTS of the last 20 s (companion/vision/stream_clock.py),
    and ``capture_latency_s`` (s) is the stream's *minimum* latency, exposure to ``read()``
    returning (the fastest frame's, not the typical one); a stream without usable PTS falls
    back to ``arrival`` with a warning. ``arrival``: the autopilot clock when ``read()``
    returns minus ``capture_latency_s``, then the stream's *typical* latency, so every frame
    carries the stream's jitter (tens of ms through FFmpeg).
    """

    kind: Literal["sitl_udp", "video"] = "sitl_udp"
    host: str = "127.0.0.1"
    port: int = field(default=5600, metadata=check(lambda v: 0 < v < 65536, "must be a port"))
    uri: str | None = None
    timeout_s: float = field(default=1.0, metadata=positive())
    capture_latency_s: float = field(default=0.0, metadata=non_negative())
    timestamps: Literal["stream", "arrival"] = "stream"
    realtime: bool = True

    def __post_init__(self) -> None:
        if self.kind == "video" and not self.uri:
            raise ProfileError("uri", "required when kind is video")


@dataclass(frozen=True)
class AttitudeHistoryConfig:
    """Attitude samples kept for frame-time interpolation (``vision.attitude``).

    A frame newer than the newest sample by at most ``max_extrapolation_s`` uses the newest
    sample (held, not extrapolated); newer than that is an error.
    """

    history_s: float = field(default=2.0, metadata=positive())
    max_extrapolation_s: float = field(default=0.05, metadata=non_negative())


@dataclass(frozen=True)
class VisionConfig:
    """Profile section ``vision``."""

    source: SourceConfig = field(default_factory=SourceConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    attitude: AttitudeHistoryConfig = field(default_factory=AttitudeHistoryConfig)


def load_vision_profile(
    path: str | Path, *, read_taught: bool = True
) -> tuple[CameraModel, TargetModel, VisionConfig, DesiredConfig]:
    """Read ``camera``, ``target``, ``vision`` and ``desired`` from a YAML profile.

    Other sections are ignored. Raises :class:`ProfileError` naming the dotted key, also for a
    ``desired.taught_file`` that cannot be read (unless ``read_taught`` is false: for the
    command that writes it).
    """
    doc = read_document(path)
    for section in ("camera", "target"):
        if section not in doc:
            raise ProfileError(section, f"missing in {path}")
    camera = build(CameraModel, doc["camera"], "camera")
    target = build(TargetModel, doc["target"], "target")
    vision = build(VisionConfig, doc.get("vision"), "vision")
    desired = build(DesiredConfig, doc.get("desired"), "desired").resolved(Path(path).parent)
    if read_taught and desired.taught_file is not None:
        load_taught(desired.taught_file)
    count = vision.detector.expected_count
    if count is not None and count != len(target.points_m):
        raise ProfileError(
            "vision.detector.expected_count",
            f"is {count} but target.points_m has {len(target.points_m)} points",
        )
    if not all(math.isfinite(c) for p in target.points_m for c in p):
        raise ProfileError("target.points_m", "must be finite")
    return camera, target, vision, desired
