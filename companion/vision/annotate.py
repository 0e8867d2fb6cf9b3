"""Draw a detection on an image for an operator: points, centroid, principal axis, s."""

from __future__ import annotations

import math

import cv2
import numpy as np


def annotate(
    image: np.ndarray, points_px: np.ndarray | None, s: np.ndarray | None, note: str = ""
) -> np.ndarray:
    """BGR copy of ``image`` with the (N, 2) detections (col, row), their centroid and
    principal axis (of the image points, as the operator sees them) and ``s`` written."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    width = out.shape[1]
    scale = max(1.0, width / 648)
    thick = max(1, round(scale))
    shift = 4
    one = 1 << shift

    def fixed(p: np.ndarray) -> tuple[int, int]:
        return round(float(p[0]) * one), round(float(p[1]) * one)

    if points_px is not None and len(points_px):
        pts = np.asarray(points_px, dtype=float)
        for k, p in enumerate(pts):
            cv2.circle(
                out, fixed(p), round(8 * scale * one), (0, 0, 255), thick, cv2.LINE_AA, shift
            )
            cv2.putText(
                out,
                str(k),
                (int(p[0] + 10 * scale), int(p[1] - 10 * scale)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4 * scale,
                (0, 0, 255),
                thick,
                cv2.LINE_AA,
            )
        centroid = pts.mean(axis=0)
        d = pts - centroid
        angle = 0.5 * math.atan2(
            2 * float(d[:, 0] @ d[:, 1]), float(d[:, 0] @ d[:, 0] - d[:, 1] @ d[:, 1])
        )
        half = 0.6 * float(np.max(np.linalg.norm(d, axis=1))) + 10 * scale
        axis = np.array([math.cos(angle), math.sin(angle)]) * half
        cv2.line(
            out,
            fixed(centroid - axis),
            fixed(centroid + axis),
            (0, 255, 255),
            thick,
            cv2.LINE_AA,
            shift,
        )
        arm = 6 * scale
        for dx, dy in ((arm, 0), (0, arm)):
            step = np.array([dx, dy])
            a, b = centroid - step, centroid + step
            cv2.line(out, fixed(a), fixed(b), (0, 255, 0), thick, cv2.LINE_AA, shift)
    lines = [note] if note else []
    if s is not None:
        lines.append("s = (" + ", ".join(f"{v:+.4f}" for v in s) + ")")
    for k, text in enumerate(lines):
        org = (int(8 * scale), int((18 + 18 * k) * scale))
        cv2.putText(
            out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 255, 0), thick, cv2.LINE_AA
        )
    return out
