"""Synthetic target images for tests and benchmarks (drawing only, no camera geometry).

Callers compute where the discs appear (pixel centres and radii) with their own projection;
this module only draws them, anti-aliased to sub-pixel accuracy by drawing each disc with
OpenCV at ``supersample`` times the resolution and averaging the blocks back down.
"""

from __future__ import annotations

import cv2
import numpy as np


def textured_ground(
    size: tuple[int, int], rng: np.random.Generator, level: float = 70.0, contrast: float = 25.0
) -> np.ndarray:
    """Float32 (rows, cols) grey ground: smooth blotches plus fine grain, around ``level``."""
    width, height = size
    coarse = rng.normal(0.0, 1.0, (max(2, height // 16), max(2, width // 16))).astype(np.float32)
    blotches = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    grain = rng.normal(0.0, 0.3, (height, width)).astype(np.float32)
    return level + contrast * 0.5 * (blotches + grain)


def add_clutter(
    image: np.ndarray,
    rng: np.random.Generator,
    count: int,
    keep_out_px: np.ndarray,
    keep_out_radius_px: float,
    max_level: float = 130.0,
) -> None:
    """Draw ``count`` grey lines, rectangles and rings (levels up to ``max_level``) in place,
    none within ``keep_out_radius_px`` of the (N, 2) points ``keep_out_px``."""
    height, width = image.shape
    drawn = 0
    while drawn < count:
        centre = rng.uniform((0, 0), (width, height))
        if (
            len(keep_out_px)
            and np.min(np.linalg.norm(keep_out_px - centre, axis=1))
            < keep_out_radius_px + 0.06 * width
        ):
            continue
        level = float(rng.uniform(20.0, max_level))
        size = rng.uniform(0.02, 0.08) * width
        c = (int(centre[0]), int(centre[1]))
        kind = drawn % 3
        if kind == 0:
            angle = rng.uniform(0, np.pi)
            d = (int(size * np.cos(angle)), int(size * np.sin(angle)))
            cv2.line(image, (c[0] - d[0], c[1] - d[1]), (c[0] + d[0], c[1] + d[1]), level, 2)
        elif kind == 1:
            half = int(size / 2)
            cv2.rectangle(image, (c[0] - half, c[1] - half), (c[0] + half, c[1] + half), level, -1)
        else:
            cv2.circle(image, c, int(size / 2), level, 2, cv2.LINE_AA)
        drawn += 1


def draw_discs(
    image: np.ndarray,
    centres_px: np.ndarray,
    radii_px: np.ndarray,
    level: float = 230.0,
    supersample: int = 16,
) -> None:
    """Blend filled discs of grey ``level`` into float ``image`` in place.

    Pixel centres are at integer coordinates: pixel (c, r) covers [c-0.5, c+0.5] x [r-0.5,
    r+0.5]; the coverage of each pixel by the disc is computed on a ``supersample`` grid.
    """
    shift = 4  # cv2 fixed-point bits for sub-pixel drawing
    f = supersample
    height, width = image.shape
    for (col, row), radius in zip(
        np.asarray(centres_px, float), np.asarray(radii_px, float), strict=True
    ):
        x0, y0 = int(np.floor(col - radius - 2)), int(np.floor(row - radius - 2))
        x1, y1 = int(np.ceil(col + radius + 3)), int(np.ceil(row + radius + 3))
        x0c, y0c, x1c, y1c = max(0, x0), max(0, y0), min(width, x1), min(height, y1)
        if x1c <= x0c or y1c <= y0c:
            continue
        patch = np.zeros(((y1 - y0) * f, (x1 - x0) * f), np.uint8)
        # Pixel k of the fine grid covers coarse [x0 - 0.5 + k/f, x0 - 0.5 + (k+1)/f].
        fx = (col - x0 + 0.5) * f - 0.5
        fy = (row - y0 + 0.5) * f - 0.5
        one = 1 << shift
        cv2.circle(
            patch,
            (round(fx * one), round(fy * one)),
            round(radius * f * one),
            255,
            -1,
            cv2.LINE_AA,
            shift,
        )
        cover = cv2.resize(patch, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        alpha = cover.astype(np.float32)[y0c - y0 : y1c - y0, x0c - x0 : x1c - x0] / 255.0
        region = image[y0c:y1c, x0c:x1c]
        region[...] = region * (1.0 - alpha) + level * alpha


def finish(
    image: np.ndarray, rng: np.random.Generator, noise_std: float = 2.0, blur_sigma_px: float = 0.0
) -> np.ndarray:
    """Blur (optics), add sensor noise, and quantize float ``image`` to uint8."""
    out = image
    if blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma_px)
    if noise_std > 0:
        out = out + rng.normal(0.0, noise_std, out.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_target(
    size: tuple[int, int],
    centres_px: np.ndarray,
    radii_px: np.ndarray,
    rng: np.random.Generator,
    noise_std: float = 2.0,
    blur_sigma_px: float = 0.7,
    clutter: int = 0,
    disc_level: float = 230.0,
) -> np.ndarray:
    """A greyscale uint8 frame of ``size`` (width, height): discs on textured ground."""
    image = textured_ground(size, rng)
    if clutter:
        add_clutter(image, rng, clutter, np.asarray(centres_px, float), float(np.max(radii_px)))
    draw_discs(image, centres_px, radii_px, disc_level)
    return finish(image, rng, noise_std, blur_sigma_px)
