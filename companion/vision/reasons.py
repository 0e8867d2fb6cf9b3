"""Why a frame gave no feature vector (one vocabulary for logs, supervisor and tests)."""

from __future__ import annotations

from enum import StrEnum


class RejectReason(StrEnum):
    """Reasons a frame is rejected; the value is what logs and JSON carry."""

    # Detection
    BAD_IMAGE = "bad_image"  # wrong size, type or channel count for the profile
    NO_CONTRAST = "no_contrast"  # nothing stands out of the background (target hidden)
    TOO_FEW_BLOBS = "too_few_blobs"  # a point is missing (occluded, out of view)
    TOO_MANY_BLOBS = "too_many_blobs"  # clutter or reflections pass the blob filter
    TOUCHING_BORDER = "touching_border"  # a blob is cut by the image edge: centroid biased
    AREA_OUTLIER = "area_outlier"  # blob areas too different to be the same target's discs
    # Attitude at the capture time
    ATTITUDE_UNAVAILABLE = "attitude_unavailable"  # no attitude telemetry yet
    ATTITUDE_TOO_OLD = "attitude_too_old"  # frame older than the attitude history
    ATTITUDE_TOO_NEW = "attitude_too_new"  # attitude telemetry stalled behind the frames
    # Geometry
    DEGENERATE = "degenerate"  # points coincide, or a ray points above the horizon
