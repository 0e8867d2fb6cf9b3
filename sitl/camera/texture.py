"""A seeded, tileable ground texture with mip levels, fixed in the NED ground plane z = 0.

The texture is cluttered but never bright: every texel lies in [GROUND_MIN, GROUND_MAX]
grey levels, well below the target's discs, so a threshold between the two separates them
(the companion's detector still has to cope with noise, blur and JPEG). It tiles with period
``size * texel_m`` in north and east, so the ground is endless.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft

GROUND_MIN = 60
GROUND_MAX = 125


@dataclass(frozen=True)
class GroundTexture:
    """Mip levels of the ground texture.

    ``levels[k]`` is a (S/2^k, S/2^k) uint8 image whose texel (col a, row b) is the ground
    point north ``x = origin_m + a * texel_m * 2^k``, east ``y = origin_m + b * texel_m * 2^k``.
    """

    levels: tuple[np.ndarray, ...]
    texel_m: float
    origin_m: float

    def texel_size(self, level: int) -> float:
        """Texel edge (m) of mip level ``level``."""
        return self.texel_m * 2**level


def _multiscale_noise(
    rng: np.random.Generator, size: int, bands: tuple[tuple[float, float], ...]
) -> np.ndarray:
    """Periodic Gaussian noise (size, size), zero mean, unit std: a weighted sum of bands.

    ``bands``: (weight, feature size in texels). Each band is white noise low-passed by a
    Gaussian in the frequency domain (a periodic blur, so the tile has no seams) and scaled to
    unit std; all bands filter one white field, so one FFT pair makes the whole texture.
    """
    white = rng.standard_normal((size, size), dtype=np.float32)
    ky = np.fft.fftfreq(size).astype(np.float32)
    kx = np.fft.rfftfreq(size).astype(np.float32)
    k2 = ky[:, None] ** 2 + kx[None, :] ** 2
    filt = np.zeros_like(k2)
    for weight, scale in bands:
        gain = np.exp(-2.0 * (math.pi * scale) ** 2 * k2)
        filt += weight * gain / math.sqrt(float(np.mean(gain**2)))  # unit-std band
    field_ = scipy.fft.irfft2(scipy.fft.rfft2(white) * filt, s=white.shape)
    return (field_ - field_.mean()) / (field_.std() + 1e-12)


def _draw_clutter(rng: np.random.Generator, canvas: np.ndarray, count: int) -> None:
    """Draw seeded rectangles, lines and blobs, wrapped at the edges so the tile stays seamless."""
    size = canvas.shape[0]
    for _ in range(count):
        kind = rng.integers(3)
        grey = int(rng.integers(GROUND_MIN, GROUND_MAX + 1))
        cx, cy = rng.uniform(0, size, 2)
        extent = rng.uniform(4, 60)
        angle = rng.uniform(0, 180)
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                centre = (float(cx + dx), float(cy + dy))
                if kind == 0:  # a tile, a box, a paving slab
                    box = cv2.boxPoints((centre, (extent, extent * rng.uniform(0.3, 1)), angle))
                    cv2.fillConvexPoly(canvas, box.astype(np.int32), grey, cv2.LINE_AA)
                elif kind == 1:  # a crack, a cable, a painted line
                    a = math.radians(angle)
                    d = extent * np.array([math.cos(a), math.sin(a)])
                    p0 = (int(centre[0] - d[0]), int(centre[1] - d[1]))
                    p1 = (int(centre[0] + d[0]), int(centre[1] + d[1]))
                    cv2.line(canvas, p0, p1, grey, int(rng.integers(1, 4)), cv2.LINE_AA)
                else:  # a stone, a leaf, a stain
                    axes = (max(1, int(extent / 3)), max(1, int(extent / 5)))
                    c = (int(centre[0]), int(centre[1]))
                    cv2.ellipse(canvas, c, axes, angle, 0, 360, grey, -1, cv2.LINE_AA)


@functools.lru_cache(maxsize=4)
def make_ground_texture(seed: int, size: int = 2048, texel_m: float = 0.004) -> GroundTexture:
    """Build (once per seed, cached) the ground texture: ``size`` texels of ``texel_m`` m.

    The default tile is 8.2 m square at 4 mm per texel: at 648x486 (500 px focal length) one
    image pixel covers 2 mm of ground at 1 m height, so the texture is only magnified below
    2 m; mip levels serve greater heights without aliasing.
    """
    rng = np.random.default_rng(seed)
    field_ = _multiscale_noise(
        rng,
        size,
        (
            (0.55, 120.0),  # patches of ~0.5 m: shade, wet and dry ground
            (0.30, 12.0),  # ~5 cm: gravel, grass clumps
            (0.15, 1.5),  # texel-scale grain
        ),
    )
    mid, half = (GROUND_MIN + GROUND_MAX) / 2, (GROUND_MAX - GROUND_MIN) / 2
    # +-3.4 std spans the range: the texture is unit-std noise at about 10 grey levels.
    base = np.clip(mid + half * field_ / 3.4, GROUND_MIN, GROUND_MAX).astype(np.uint8)
    _draw_clutter(rng, base, count=size // 8)
    levels = [base]
    while levels[-1].shape[0] > 64:
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP))
    for level in levels:
        level.setflags(write=False)
    return GroundTexture(levels=tuple(levels), texel_m=texel_m, origin_m=-size * texel_m / 2)
