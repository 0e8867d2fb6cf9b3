"""The true camera image: textured ground, the target's discs, blur and noise.

One call of :meth:`CameraRenderer.render` makes one frame from the true pose:

1. ``ground``: the seeded ground texture warped by the ground-plane homography (one
   ``cv2.warpPerspective`` from the mip level matching the ground footprint of a pixel on the
   optical axis; bilinear when magnified, nearest otherwise);
2. ``discs``: each target point as a bright disc, anti-aliased, centred on its projection;
3. ``blur``: an optional Gaussian blur (optics);
4. ``noise``: seeded sensor noise, cut from a few noise frames precomputed at start-up.

Discs are drawn as circles of radius ``r = f_px * disc_radius_m / depth`` about the projected
centre, with coverage ``clip(r - d + 0.5, 0, 1)`` at distance ``d`` of a pixel centre. That
blob is radially symmetric about the projected point, so its intensity-weighted centroid is the
projection itself up to sampling error (about 0.01 px). The perspective-exact image of a tilted
disc is an ellipse whose centroid is off the projected centre by 0.05-0.2 px at 0.3 rad of tilt;
the circle is the deliberate simplification, so the truth log's projected points are the
centroids a perfect detector would measure.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sitl.camera.pinhole import (
    MIN_DEPTH_M,
    image_size,
    inside_image,
    intrinsics,
    project_points,
    rotation_body_to_ned,
)
from sitl.camera.texture import GroundTexture, make_ground_texture
from sitl.config import CameraConfig, TargetConfig

DISC_GREY = 230
# Without texture the ground is a flat grey in the texture's range.
FLAT_GROUND_GREY = 90
# Above the horizon (only at extreme tilt) and with the lens on the ground (landed).
SKY_GREY = 180
LANDED_GREY = 25
# Below this height (m) the camera sits on the ground and sees nothing.
MIN_HEIGHT_M = 1e-3
# Noise frames are cut at a random offset within this margin (px) of a larger buffer.
NOISE_MARGIN_PX = 32
NOISE_BUFFER_BYTES = 24_000_000


@dataclass
class RenderedFrame:
    """One rendered frame.

    ``image``: (H, W) uint8 greyscale. ``points_px``: (N, 2) projected (col, row) of every
    target point in binned pixels (NaN behind the camera), whether drawn or not.
    ``in_image``: (N,) bool, point in front of the camera with its centre inside the image.
    ``visible``: the target is not hidden and every point is inside the image.
    """

    image: np.ndarray
    points_px: np.ndarray
    in_image: np.ndarray
    visible: bool


class _NoiseSource:
    """Seeded Gaussian pixel noise, cut from a few precomputed frames at random offsets.

    Fresh Gaussian noise costs ~2 ms per 648x486 frame; cutting a window at a random offset of
    one of a few buffers costs two saturating uint8 additions. Each frame's noise is i.i.d.
    across pixels; consecutive frames are shifted copies of a buffer, which no detector can
    exploit. Stored as positive and negative parts so cv2.add/cv2.subtract saturate at 0/255.
    """

    def __init__(self, width: int, height: int, std: float, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._size = (width, height)
        bh, bw = height + NOISE_MARGIN_PX, width + NOISE_MARGIN_PX
        count = int(min(4, max(1, NOISE_BUFFER_BYTES // (2 * bh * bw))))
        self._pos: list[np.ndarray] = []
        self._neg: list[np.ndarray] = []
        for _ in range(count):
            noise = np.rint(self._rng.standard_normal((bh, bw), dtype=np.float32) * std)
            noise = np.clip(noise, -255, 255)
            self._pos.append(np.maximum(noise, 0).astype(np.uint8))
            self._neg.append(np.maximum(-noise, 0).astype(np.uint8))

    def apply(self, image: np.ndarray) -> None:
        """Add one frame of noise to ``image`` (H, W) uint8 in place."""
        width, height = self._size
        k = int(self._rng.integers(len(self._pos)))
        ox, oy = (int(v) for v in self._rng.integers(NOISE_MARGIN_PX + 1, size=2))
        cv2.add(image, self._pos[k][oy : oy + height, ox : ox + width], dst=image)
        cv2.subtract(image, self._neg[k][oy : oy + height, ox : ox + width], dst=image)


def ground_homography(
    R_NC: np.ndarray,
    position_ned: np.ndarray,
    fx: float,
    cx: float,
    cy: float,
    texel_m: float,
    origin_m: float,
) -> np.ndarray:
    """Homography (3x3) from texel (col a, row b) to image pixel (col, row).

    Texel (a, b) is the ground point NED ``(origin + a texel, origin + b texel, 0)``; its camera
    coordinates are ``R_NC^T (g - p)`` = ``[c0 c1 t] (x, y, 1)`` with ``c_i`` the columns of R^T.
    """
    Rt = R_NC.T
    K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
    ground_to_cam = np.column_stack([Rt[:, 0], Rt[:, 1], -Rt @ position_ned])
    texel_to_ground = np.array(
        [[texel_m, 0.0, origin_m], [0.0, texel_m, origin_m], [0.0, 0.0, 1.0]]
    )
    return K @ ground_to_cam @ texel_to_ground


def mip_level(texture: GroundTexture, footprint_m: float) -> int:
    """Finest mip level whose texel is no larger than a pixel's ground footprint (m)."""
    if footprint_m <= texture.texel_m:
        return 0
    level = math.floor(math.log2(footprint_m / texture.texel_m))
    return min(level, len(texture.levels) - 1)


class CameraRenderer:
    """Renders what the SITL camera sees from the true pose (see the module docstring)."""

    def __init__(self, cam: CameraConfig, target: TargetConfig) -> None:
        self._cam = cam
        self._target = target
        self._fx, self._cx, self._cy, self._width, self._height = intrinsics(cam)
        self._points = np.asarray(target.points_m, dtype=float).reshape(-1, 3)
        self._texture = make_ground_texture(cam.seed) if cam.ground_texture else None
        self._noise = (
            _NoiseSource(self._width, self._height, cam.noise_std, cam.seed + 1)
            if cam.noise_std > 0
            else None
        )
        self._hidden = False
        # Wall time (s) of each stage of the last render: for benchmarks and the sim's log.
        self.last_stage_s: dict[str, float] = {}

    @property
    def size(self) -> tuple[int, int]:
        """Image size (width, height) in binned pixels."""
        return image_size(self._cam)

    def set_hidden(self, hidden: bool) -> None:
        """Hide (True) or show the target from now on, on top of the profile's time window."""
        self._hidden = bool(hidden)

    def is_hidden(self, t: float) -> bool:
        """Whether the target is hidden at simulation time ``t`` (s)."""
        start = self._target.hidden_from_s
        in_window = start is not None and start <= t < start + self._target.hidden_for_s
        return self._hidden or in_window

    def render(
        self, t: float, position_ned: Sequence[float], q_body_to_ned: Sequence[float]
    ) -> RenderedFrame:
        """Render the frame captured at time ``t`` (s) from the true pose.

        ``position_ned``: camera (= vehicle) position, NED, m. ``q_body_to_ned``: attitude
        quaternion (w, x, y, z) rotating body FRD (= camera) to NED.
        """
        t0 = time.perf_counter()
        position = np.asarray(position_ned, dtype=float)
        R_NC = rotation_body_to_ned(q_body_to_ned)
        points_px, depth = project_points(self._points, position, q_body_to_ned, self._cam)
        in_image = inside_image(points_px, depth, self._cam)
        hidden = self.is_hidden(t)

        image = self._ground(R_NC, position)
        t1 = time.perf_counter()
        if not hidden:
            for k in np.flatnonzero(in_image):
                radius = self._fx * self._target.disc_radius_m / depth[k]
                draw_disc(image, points_px[k, 0], points_px[k, 1], radius, DISC_GREY)
        t2 = time.perf_counter()
        if self._cam.blur_sigma_px > 0:
            cv2.GaussianBlur(image, (0, 0), self._cam.blur_sigma_px, dst=image)
        t3 = time.perf_counter()
        if self._noise is not None:
            self._noise.apply(image)
        t4 = time.perf_counter()
        self.last_stage_s = {"ground": t1 - t0, "discs": t2 - t1, "blur": t3 - t2, "noise": t4 - t3}
        return RenderedFrame(
            image=image,
            points_px=points_px,
            in_image=in_image,
            visible=bool(not hidden and in_image.all()),
        )

    def _ground(self, R_NC: np.ndarray, position: np.ndarray) -> np.ndarray:
        """The ground image (H, W) uint8 without the target."""
        shape = (self._height, self._width)
        height_m = -position[2]
        if height_m < MIN_HEIGHT_M:
            return np.full(shape, LANDED_GREY, np.uint8)
        if self._texture is None:
            image = np.full(shape, FLAT_GROUND_GREY, np.uint8)
            self._paint_sky(image, R_NC)
            return image
        # Ground footprint of one pixel on the optical axis: slant range / (f cos incidence).
        axis_down = max(R_NC[2, 2], 0.05)
        footprint_m = height_m / (self._fx * axis_down**2)
        level = mip_level(self._texture, footprint_m)
        # Bilinear only when magnifying: minified from the matching mip level, nearest
        # sampling looks the same (the level is already low-passed) at a third of the cost.
        magnified = footprint_m < self._texture.texel_size(level)
        interpolation = cv2.INTER_LINEAR if magnified else cv2.INTER_NEAREST
        H = ground_homography(
            R_NC,
            position,
            self._fx,
            self._cx,
            self._cy,
            self._texture.texel_size(level),
            self._texture.origin_m,
        )
        image = cv2.warpPerspective(
            self._texture.levels[level],
            np.linalg.inv(H),
            (self._width, self._height),
            flags=interpolation | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_WRAP,
        )
        self._paint_sky(image, R_NC)
        return image

    def _paint_sky(self, image: np.ndarray, R_NC: np.ndarray) -> None:
        """Overwrite pixels whose ray misses the ground (points up); a no-op when looking down.

        A pixel's ray in NED is ``R_NC (col - cx, row - cy, f)``; it meets the ground below
        the camera iff its NED z component is positive, a linear function of (col, row).
        """
        a, b, c = R_NC[2, 0], R_NC[2, 1], R_NC[2, 2] * self._fx
        cols = np.array([0.0, self._width - 1.0]) - self._cx
        rows = np.array([0.0, self._height - 1.0]) - self._cy
        corners = a * cols[None, :] + b * rows[:, None] + c
        if (corners > MIN_DEPTH_M).all():
            return
        col = np.arange(self._width) - self._cx
        row = np.arange(self._height) - self._cy
        sky = (a * col[None, :] + b * row[:, None] + c) <= MIN_DEPTH_M
        image[sky] = SKY_GREY


def draw_disc(image: np.ndarray, col: float, row: float, radius_px: float, grey: int) -> None:
    """Blend an anti-aliased disc of ``radius_px`` centred at (col, row) into ``image`` in place.

    Coverage of a pixel at distance d from the centre is ``clip(radius - d + 0.5, 0, 1)``,
    radially symmetric about (col, row) so the blob's weighted centroid is (col, row). Only a
    window of ``radius + 1`` px around the centre is touched; it is clipped to the image.
    """
    h, w = image.shape[:2]
    reach = radius_px + 1.0
    c0, c1 = max(0, math.floor(col - reach)), min(w, math.ceil(col + reach) + 1)
    r0, r1 = max(0, math.floor(row - reach)), min(h, math.ceil(row + reach) + 1)
    if c0 >= c1 or r0 >= r1:
        return
    dc = np.arange(c0, c1, dtype=np.float32) - np.float32(col)
    dr = np.arange(r0, r1, dtype=np.float32) - np.float32(row)
    dist = np.sqrt(dr[:, None] ** 2 + dc[None, :] ** 2)
    coverage = np.clip(np.float32(radius_px + 0.5) - dist, 0.0, 1.0)
    window = image[r0:r1, c0:c1]
    blended = window + coverage * (np.float32(grey) - window)
    window[...] = np.rint(blended).astype(np.uint8)
