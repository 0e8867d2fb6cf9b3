"""Frame + attitude history -> feature vector s (docs/model.md section 3), per frame.

The only impure parts are the detector's region of interest and the s4 unwrapper, both
owned by :class:`VisionPipeline`; :func:`features_from_points` is a pure function.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.desired import DesiredConfig, load_taught
from companion.vision.attitude import (
    AttitudeHistory,
    AttitudeTooNewError,
    AttitudeTooOldError,
    AttitudeUnavailableError,
)
from companion.vision.camera import (
    Intrinsics,
    binning_of,
    camera_to_body,
    intrinsics,
    normalized_to_rays,
    pixels_to_normalized,
)
from companion.vision.config import CameraModel, TargetModel, VisionConfig
from companion.vision.detector import PointDetector
from companion.vision.frame import Frame
from companion.vision.geometry import matrix_to_euler, quat_to_matrix, virtual_from_body
from companion.vision.moments import (
    S4Unwrapper,
    a_star_from_target,
    image_moments,
    moments_features,
    project_to_virtual,
    s4_at_desired,
)
from companion.vision.reasons import RejectReason


@dataclass(frozen=True)
class FeatureModel:
    """What maps detected pixels to s for one profile.

    ``lambda_m`` focal length (m); ``a_star_m2`` a* (m^2, from the profile or the target
    geometry); ``s4_offset_rad`` raw s4 at the desired pose (subtracted); ``R_BC`` camera ->
    FRD body mounting rotation.
    """

    camera: CameraModel
    lambda_m: float
    a_star_m2: float
    s4_offset_rad: float
    R_BC: np.ndarray
    _intrinsics: dict[int, Intrinsics] = field(default_factory=dict, compare=False, repr=False)

    def intrinsics(self, binning: int) -> Intrinsics:
        """Intrinsics for frames binned by ``binning`` (cached)."""
        if binning not in self._intrinsics:
            self._intrinsics[binning] = intrinsics(self.camera, binning)
        return self._intrinsics[binning]


def make_feature_model(
    camera: CameraModel, target: TargetModel, desired: DesiredConfig
) -> FeatureModel:
    """The profile's feature model; a* (and s4*) from ``desired.taught_file`` when set, else
    a* from ``desired.a_star_m2`` or the target geometry."""
    lam = camera.focal_length_m
    a_star = desired.a_star_m2
    if a_star is None:
        a_star = a_star_from_target(target.points_m, desired.height_m, lam)
    offset = s4_at_desired(target.points_m, desired.height_m, desired.yaw_rad, lam)
    if desired.taught_file is not None:
        taught = load_taught(desired.taught_file)
        a_star, offset = taught.a_star_m2, taught.s_star[3]
    return FeatureModel(camera, lam, a_star, offset, camera_to_body(camera))


def virtual_points(
    points_px: np.ndarray, intr: Intrinsics, R_VB: np.ndarray, R_BC: np.ndarray
) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) points (u^v, n^v) in m on the virtual image plane.

    ``R_VB = Ry(theta) Rx(phi)`` at the capture time, ``R_BC`` the camera mounting.
    """
    rays_c = normalized_to_rays(pixels_to_normalized(points_px, intr))
    return project_to_virtual(rays_c, R_VB @ R_BC, intr.lambda_m)


def features_from_points(
    points_px: np.ndarray, intr: Intrinsics, R_VB: np.ndarray, model: FeatureModel
) -> np.ndarray:
    """Raw ``s`` (s4 neither unwrapped nor offset) of detected pixels seen with ``R_VB``."""
    return moments_features(
        virtual_points(points_px, intr, R_VB, model.R_BC), model.lambda_m, model.a_star_m2
    )


@dataclass(frozen=True)
class FeatureResult:
    """Features of one frame.

    ``s`` = (s1, s2, s3, s4): s1..s3 dimensionless, s4 (rad) unwrapped and relative to the
    desired pose; None when rejected, with ``reason`` and ``detail`` saying why.
    ``points_px`` (N, 2) detections (col, row), ``points_virtual_m`` (N, 2) the same on the
    virtual image plane (m), ``roll_pitch_rad`` the attitude used, ``a_m2`` the moment a.
    """

    s: np.ndarray | None
    capture_time_us: int
    frame_number: int
    reason: RejectReason | None = None
    detail: str = ""
    points_px: np.ndarray | None = None
    points_virtual_m: np.ndarray | None = None
    roll_pitch_rad: tuple[float, float] | None = None
    a_m2: float | None = None
    used_roi: bool = False

    @property
    def ok(self) -> bool:
        return self.s is not None


_ATTITUDE_REASONS = {
    AttitudeUnavailableError: RejectReason.ATTITUDE_UNAVAILABLE,
    AttitudeTooOldError: RejectReason.ATTITUDE_TOO_OLD,
    AttitudeTooNewError: RejectReason.ATTITUDE_TOO_NEW,
}


def features_from_frame(
    frame: Frame,
    history: AttitudeHistory,
    detector: PointDetector,
    model: FeatureModel,
    unwrapper: S4Unwrapper | None = None,
) -> FeatureResult:
    """Detect, look up the attitude at the capture time, and compute s for one frame.

    Never raises for a frame without features: the result carries the reason.
    """
    stamp, number = frame.capture_time_us, frame.number
    detection = detector.detect(frame.image)
    if not detection.ok or detection.points_px is None:
        return FeatureResult(None, stamp, number, detection.reason, detection.detail)
    points = detection.points_px
    try:
        quat = history.at(stamp)
    except (AttitudeUnavailableError, AttitudeTooOldError, AttitudeTooNewError) as exc:
        return FeatureResult(
            None, stamp, number, _ATTITUDE_REASONS[type(exc)], str(exc), points_px=points
        )
    R_VB = virtual_from_body(quat_to_matrix(quat))
    roll, pitch, _ = matrix_to_euler(R_VB)
    binning = frame.binning or binning_of(frame.image.shape, model.camera.sensor_px)
    intr = model.intrinsics(binning)
    try:
        pv = virtual_points(points, intr, R_VB, model.R_BC)
        s = moments_features(pv, model.lambda_m, model.a_star_m2)
    except ValueError as exc:
        return FeatureResult(None, stamp, number, RejectReason.DEGENERATE, str(exc), points)
    _, _, mu20, mu02, _ = image_moments(pv)
    s4 = unwrapper(float(s[3])) if unwrapper is not None else float(s[3]) - model.s4_offset_rad
    s = np.array([s[0], s[1], s[2], s4])
    return FeatureResult(
        s,
        stamp,
        number,
        None,
        detection.detail,
        points,
        pv,
        (roll, pitch),
        mu20 + mu02,
        detection.used_roi,
    )


class VisionPipeline:
    """The per-profile vision state the daemon owns: detector (with its region of interest),
    feature model, s4 unwrapper, and the attitude history telemetry appends to."""

    def __init__(
        self,
        camera: CameraModel,
        target: TargetModel,
        vision: VisionConfig,
        desired: DesiredConfig,
    ) -> None:
        self.model = make_feature_model(camera, target, desired)
        self.detector = PointDetector(vision.detector, camera, len(target.points_m), vision.roi)
        self.unwrapper = S4Unwrapper(offset_rad=self.model.s4_offset_rad)
        self.history = AttitudeHistory(
            int(vision.attitude.history_s * 1e6), int(vision.attitude.max_extrapolation_s * 1e6)
        )

    def process(self, frame: Frame) -> FeatureResult:
        """Features of ``frame`` using the attitude history at its capture time.

        CPU-bound (about 1 ms at 648x486, a few ms at full resolution, see
        scripts/bench_vision.py) and OpenCV releases the GIL: an asyncio caller can run it
        with ``await asyncio.to_thread(pipeline.process, frame)``; the history is
        thread-safe, the detector and unwrapper are not (one frame at a time).
        """
        return features_from_frame(frame, self.history, self.detector, self.model, self.unwrapper)

    def reset(self) -> None:
        """Forget the region of interest and the s4 branch (after the target was lost)."""
        self.detector.reset()
        self.unwrapper.reset()
