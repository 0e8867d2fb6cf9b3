"""Target point detection: blobs with sub-pixel centroids, or the reason there are none.

Segmentation is a threshold and outer contours. Each accepted blob's centre is the
centroid of its coverage estimated against the local background (a plane fitted to the
pixels around it), over the blob grown by one pixel so that the anti-aliased, blurred edge
is weighed symmetrically. Background-relative weighting is what makes the centroid sub-pixel
on textured ground (measured: ten times better than raw intensity over a global level).

With the region-of-interest path, only a window around each point of the last good
detection is searched; any doubt in any window falls back to the whole frame. A frame
without the target is a :class:`Detection` with a :class:`RejectReason`, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.camera import binning_of
from companion.vision.config import CameraModel, DetectorConfig, RoiConfig
from companion.vision.reasons import RejectReason

_GROW_KERNEL = np.ones((3, 3), np.uint8)
_GROW_ITERATIONS = 1  # px the blob mask is grown by before weighting


@dataclass(frozen=True)
class Detection:
    """Result of one detection.

    ``points_px`` (N, 2) holds (col, row) sub-pixel centres in the frame's pixels, in no
    particular order, and ``areas_px`` their thresholded areas (px); both are None when
    ``reason`` is set. ``detail`` says what was found, for logs. ``used_roi`` is True when the
    windows around the last detection sufficed.
    """

    points_px: np.ndarray | None
    areas_px: np.ndarray | None
    reason: RejectReason | None
    detail: str
    used_roi: bool = False

    @property
    def ok(self) -> bool:
        return self.reason is None


def _reject(reason: RejectReason, detail: str) -> Detection:
    return Detection(None, None, reason, detail)


@dataclass(frozen=True)
class _Blob:
    x: int  # bounding box in the searched image (px)
    y: int
    w: int
    h: int
    area: float  # thresholded pixels (holes excluded)
    mask: np.ndarray  # (h, w) uint8, 1 on the blob's pixels within its bounding box


def _median_u8(image: np.ndarray) -> float:
    """Median of a uint8 image via its histogram (a sort costs ten times more)."""
    hist = cv2.calcHist([np.ascontiguousarray(image)], [0], None, [256], [0, 256]).ravel()
    return float(np.searchsorted(np.cumsum(hist), 0.5 * image.size))


def _weighted_centre(
    window: np.ndarray, blob_mask: np.ndarray, x0: int, y0: int
) -> tuple[float, float]:
    """Centre (col, row) of one blob: the centroid of its coverage estimated against the
    local background, offset by the window's origin (``x0``, ``y0``).

    The background is a plane fitted (least squares, outliers dropped once) to the pixels
    around the blob, so a lit or textured ground does not pull the centre; the coverage of
    each pixel is ``(I - plane) / (L - plane)`` with ``L`` the blob's core level, which
    weighs a uniform disc uniformly whatever lies under its edge. Only the blob grown by one
    pixel is weighed: every pixel further out adds texture, not disc (measured: growing by
    two doubled the error on textured ground).
    """
    mask = blob_mask.astype(np.uint8)
    grown = cv2.dilate(mask, _GROW_KERNEL, iterations=_GROW_ITERATIONS)
    img = window.astype(np.float32)
    ring = 1 - grown
    plane = _background_plane(img, ring)
    if plane is None:
        ys, xs = np.nonzero(mask)
        return x0 + float(xs.mean()), y0 + float(ys.mean())
    core = cv2.erode(mask, _GROW_KERNEL) if np.count_nonzero(mask) > 9 else mask
    level = cv2.mean(img, mask=core)[0] if core.any() else float(img[mask > 0].max())
    weights = (img - plane) / np.maximum(level - plane, 1.0)
    m = cv2.moments(weights * grown)
    if m["m00"] <= 0:
        ys, xs = np.nonzero(mask)
        return x0 + float(xs.mean()), y0 + float(ys.mean())
    return x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]


def _fit_plane(img: np.ndarray, ring: np.ndarray) -> np.ndarray | None:
    """Least-squares plane ``c0 col + c1 row + c2`` through ``img`` where ``ring`` is 1."""
    g = cv2.moments(ring, binaryImage=True)
    if g["m00"] < 6:
        return None
    v = cv2.moments(img * ring)
    # Normal equations in coordinates centred on the ring's centroid (well conditioned),
    # solved by Cramer's rule: np.linalg.solve costs more than the fit itself here.
    n = g["m00"]
    mx, my = g["m10"] / n, g["m01"] / n
    sxx, sxy, syy = g["mu20"], g["mu11"], g["mu02"]
    mean_v = v["m00"] / n
    sxv = v["m10"] - mx * v["m00"]
    syv = v["m01"] - my * v["m00"]
    det = sxx * syy - sxy * sxy
    if det <= 1e-9 * (sxx * syy + 1e-30):
        return None  # the ring is (nearly) a line: no plane through it
    a = (sxv * syy - syv * sxy) / det
    b = (syv * sxx - sxv * sxy) / det
    return np.array([a, b, mean_v - a * mx - b * my])


def _background_plane(img: np.ndarray, ring: np.ndarray) -> np.ndarray | None:
    """Background under a blob (float32 image of ``img``'s shape), from the ``ring`` pixels.

    Fitted twice: ring pixels far from the first plane (clutter, a neighbour's edge) are
    left out of the second fit so that they cannot tilt it.
    """
    rows = np.arange(img.shape[0], dtype=np.float32)[:, None]
    cols = np.arange(img.shape[1], dtype=np.float32)[None, :]
    coef = _fit_plane(img, ring)
    if coef is None:
        return None
    plane = (coef[0] * cols + coef[1] * rows + coef[2]).astype(np.float32)
    resid = np.abs(img - plane)
    values = resid[ring > 0]
    spread = float(np.partition(values, values.size // 2)[values.size // 2])  # median
    outliers = (resid > 4.0 * 1.4826 * spread + 1e-6) & (ring > 0)
    if outliers.any():
        coef2 = _fit_plane(img, ((ring > 0) & ~outliers).astype(np.uint8))
        if coef2 is not None:
            plane = (coef2[0] * cols + coef2[1] * rows + coef2[2]).astype(np.float32)
    return plane


class PointDetector:
    """Finds the target's points in frames of ``camera`` (any integer binning of its sensor).

    Stateful only for the region of interest: the last good detection. Not thread-safe.
    """

    def __init__(
        self,
        config: DetectorConfig,
        camera: CameraModel,
        expected_count: int,
        roi: RoiConfig | None = None,
    ) -> None:
        self.config = config
        self.camera = camera
        self.expected_count = config.expected_count or expected_count
        self.roi = roi if roi is not None else RoiConfig(enabled=False)
        self._last: Detection | None = None
        self._last_binning = 0

    def reset(self) -> None:
        """Forget the last detection: the next frame is searched whole."""
        self._last = None

    def detect(self, image: np.ndarray) -> Detection:
        """Detect the target points in ``image`` (greyscale, or BGR for ``color``)."""
        try:
            binning = binning_of(image.shape, self.camera.sensor_px)
            score = self._score_image(image)
        except ValueError as exc:
            self._last = None
            return _reject(RejectReason.BAD_IMAGE, str(exc))
        scale = self.camera.binning / binning  # profile px -> this frame's px
        result = None
        if self.roi.enabled and self._last is not None and self._last_binning == binning:
            result = self._detect_roi(score, scale)
        if result is None:
            result = self._detect_full(score, scale)
        self._last = result if result.ok else None
        self._last_binning = binning
        return result

    # ------------------------------------------------------------------ image preparation

    def _score_image(self, image: np.ndarray) -> np.ndarray:
        """uint8 image in which target blobs are bright."""
        if image.dtype != np.uint8:
            raise ValueError(f"image must be 8-bit, got {image.dtype}")
        polarity = self.config.polarity
        if polarity == "color":
            if image.ndim != 3 or image.shape[2] != 3:
                raise ValueError("color polarity needs a BGR image")
            hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
            return cv2.inRange(hsv, np.array(self.config.hsv_low), np.array(self.config.hsv_high))
        if image.ndim == 3:
            if image.shape[2] != 3:
                raise ValueError(f"expected 1 or 3 channels, got {image.shape[2]}")
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif image.ndim != 2:
            raise ValueError(f"expected a 2-D image, got shape {image.shape}")
        return cv2.bitwise_not(image) if polarity == "dark" else image

    def _level(self, score: np.ndarray) -> float | None:
        """Threshold level of a region, or None if it has no contrast."""
        step = max(1, int(math.sqrt(score.size / 4096)))  # a few thousand pixels suffice
        median = _median_u8(score[::step, ::step])
        peak = cv2.minMaxLoc(score)[1]
        if peak - median < self.config.min_contrast:
            return None
        if self.config.threshold is not None:
            return self.config.threshold
        return 0.5 * (median + peak)

    # ------------------------------------------------------------------ segmentation

    def _blobs(self, score: np.ndarray, level: float, scale: float) -> list[_Blob]:
        """Candidate blobs of a region above ``level`` that pass the area and fill filters.

        Outer contours rather than connected-component labelling: the labelling touches
        every pixel again (7.5 ms at 2592x1944 against 0.8 ms), the contours only the blobs.
        """
        _, binary = cv2.threshold(score, level, 1, cv2.THRESH_BINARY)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        lo = self.config.min_area_px * scale * scale
        hi = self.config.max_area_px * scale * scale
        blobs = []
        for contour in contours:
            x, y, w, h = cv2.boundingRect(contour)
            if w * h < lo:
                continue  # most contours: noise specks, cheap to drop before any drawing
            mask = np.zeros((h, w), np.uint8)
            cv2.drawContours(mask, [contour], -1, 1, -1, offset=(-x, -y))
            mask &= binary[y : y + h, x : x + w]  # holes are not blob
            area = float(cv2.countNonZero(mask))
            if lo <= area <= hi and area >= self.config.min_fill * w * h:
                blobs.append(_Blob(x, y, w, h, area, mask))
        return blobs

    def _centre(self, score: np.ndarray, blob: _Blob) -> tuple[float, float]:
        """Sub-pixel centre (col, row) of ``blob`` in the region's pixels."""
        pad = _GROW_ITERATIONS + max(2, int(0.5 * math.sqrt(blob.area)))
        rows, cols = score.shape
        x0, y0 = max(0, blob.x - pad), max(0, blob.y - pad)
        x1, y1 = min(cols, blob.x + blob.w + pad), min(rows, blob.y + blob.h + pad)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        mask[blob.y - y0 : blob.y - y0 + blob.h, blob.x - x0 : blob.x - x0 + blob.w] = blob.mask
        return _weighted_centre(score[y0:y1, x0:x1], mask, x0, y0)

    # ------------------------------------------------------------------ whole frame

    def _detect_full(self, score: np.ndarray, scale: float) -> Detection:
        level = self._level(score)
        if level is None:
            return _reject(RejectReason.NO_CONTRAST, "no blob stands out of the background")
        blobs = self._blobs(score, level, scale)
        n = self.expected_count
        if len(blobs) != n:
            reason = RejectReason.TOO_FEW_BLOBS if len(blobs) < n else RejectReason.TOO_MANY_BLOBS
            areas = ", ".join(f"{b.area:.0f}" for b in blobs)
            return _reject(
                reason, f"found {len(blobs)} blobs, expected {n} (level {level:.0f}; areas {areas})"
            )
        rows, cols = score.shape
        for b in blobs:
            if b.x == 0 or b.y == 0 or b.x + b.w >= cols or b.y + b.h >= rows:
                return _reject(
                    RejectReason.TOUCHING_BORDER,
                    f"blob at col {b.x + b.w / 2:.0f}, row {b.y + b.h / 2:.0f} touches the border",
                )
        areas = np.array([b.area for b in blobs])
        outlier = self._area_outlier(areas)
        if outlier:
            return _reject(RejectReason.AREA_OUTLIER, outlier)
        points = np.array([self._centre(score, b) for b in blobs])
        return Detection(points, areas, None, f"{n} blobs, full frame")

    def _area_outlier(self, areas: np.ndarray) -> str | None:
        ratio = float(areas.max() / areas.min())
        if ratio > self.config.max_area_ratio:
            return (
                f"blob areas {', '.join(f'{a:.0f}' for a in areas)} px differ by {ratio:.1f}x"
                f" (max {self.config.max_area_ratio}x)"
            )
        return None

    # ------------------------------------------------------------------ region of interest

    def _detect_roi(self, score: np.ndarray, scale: float) -> Detection | None:
        """Search a window around each last point; None means "fall back to full frame"."""
        last = self._last
        assert last is not None and last.points_px is not None and last.areas_px is not None
        rows, cols = score.shape
        points, areas = [], []
        for (col, row), area in zip(last.points_px, last.areas_px, strict=True):
            half = self.roi.radius_scale * math.sqrt(area / math.pi) + self.roi.margin_px * scale
            x0, y0 = max(0, int(col - half)), max(0, int(row - half))
            x1, y1 = min(cols, int(col + half) + 2), min(rows, int(row + half) + 2)
            window = score[y0:y1, x0:x1]
            if window.size == 0:
                return None
            level = self._level(window)
            if level is None:
                return None
            blobs = self._blobs(window, level, scale)
            if len(blobs) != 1:
                return None
            b = blobs[0]
            # A blob cut by the window (not only by the image) may extend beyond it.
            if b.x == 0 or b.y == 0 or b.x + b.w >= window.shape[1] or b.y + b.h >= window.shape[0]:
                return None
            c, r = self._centre(window, b)
            points.append((x0 + c, y0 + r))
            areas.append(b.area)
        pts = np.array(points)
        # Overlapping windows can find the same blob twice.
        d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        if d.min() < 1.0:
            return None
        area_arr = np.array(areas)
        if self._area_outlier(area_arr):
            return None
        return Detection(pts, area_arr, None, f"{len(pts)} blobs, region of interest", True)
