"""Benchmark: detection + moments per frame (issue 3), on one core.

Renders a slow approach of the paper's target (textured ground, clutter, noise, blur) at the
SITL's streamed 648x486 and at the full 2592x1944 sensor, then times
``VisionPipeline.process`` (detect, attitude lookup, virtual-camera moments, s4 unwrap) on
>= 500 frames played back and forth, with the region-of-interest path and with whole-frame
search. JPEG decoding is timed separately (it is the frame source's cost, not the pipeline's).

    PYTHONPATH=. .venv/bin/python scripts/bench_vision.py [--frames 600]

Last line: one JSON object with median_ms_648, p99_ms_648, median_ms_2592, p99_ms_2592,
fullframe_median_ms_2592 (and a few more keys).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import cv2
import numpy as np

from companion.desired import DesiredConfig
from companion.vision.config import (
    AttitudeHistoryConfig,
    CameraModel,
    RoiConfig,
    TargetModel,
    VisionConfig,
)
from companion.vision.frame import Frame
from companion.vision.geometry import euler_to_matrix, euler_to_quat
from companion.vision.pipeline import VisionPipeline
from companion.vision.synthetic import render_target

POINTS = np.array([[0.25, 0.2, 0.0], [-0.25, 0.2, 0.0], [-0.25, -0.2, 0.0], [0.25, -0.2, 0.0]])
CAMERA = CameraModel(focal_length_m=2.8e-3, sensor_px=(2592, 1944), pixel_size_m=1.4e-6, binning=4)
TARGET = TargetModel(points_m=tuple(map(tuple, POINTS)), disc_radius_m=0.03)
FRAME_PERIOD_US = 100_000


def trajectory(n: int) -> list[tuple[np.ndarray, float, float, float]]:
    """A slow descent from the paper's start toward the target, with some tilt and yaw."""
    out = []
    for k in range(n):
        f = k / max(1, n - 1)
        pos = np.array([-1.0 + 0.7 * f, -0.6 + 0.45 * f, -3.0 + 1.2 * f])
        out.append((pos, 0.06 * np.sin(3 * f), -0.05 * np.cos(2 * f), -0.174 + 0.3 * f))
    return out


def render(pose, binning: int, seed: int) -> np.ndarray:
    pos, roll, pitch, yaw = pose
    pc = (POINTS - pos) @ euler_to_matrix(roll, pitch, yaw)  # R_NC^T (p - zeta), row-wise
    f = 2000.0 / binning
    w, h = 2592 // binning, 1944 // binning
    centres = np.column_stack(
        ((w - 1) / 2 + f * pc[:, 0] / pc[:, 2], (h - 1) / 2 + f * pc[:, 1] / pc[:, 2])
    )
    radii = f * 0.03 / pc[:, 2]
    rng = np.random.default_rng(seed)
    return render_target((w, h), centres, radii, rng, 2.0, 0.7 * 4 / binning, clutter=20)


def run(images, poses, binning: int, roi: bool, frames: int) -> tuple[np.ndarray, int]:
    # The history must cover the whole rendered trajectory (its frames are replayed).
    vision = replace(
        VisionConfig(),
        roi=RoiConfig(enabled=roi),
        attitude=AttitudeHistoryConfig(history_s=len(images) * FRAME_PERIOD_US / 1e6 + 1.0),
    )
    pipeline = VisionPipeline(CAMERA, TARGET, vision, DesiredConfig())
    order = list(range(len(images))) + list(range(len(images) - 2, 0, -1))  # back and forth
    for k, (_, roll, pitch, yaw) in enumerate(poses):
        pipeline.history.append(k * FRAME_PERIOD_US, euler_to_quat(roll, pitch, yaw))
    times, ok = [], 0
    for n in range(frames + 20):
        i = order[n % len(order)]
        frame = Frame(images[i], n, i * FRAME_PERIOD_US, binning)
        t0 = time.perf_counter_ns()
        result = pipeline.process(frame)
        dt = time.perf_counter_ns() - t0
        if n >= 20:  # warm-up excluded
            times.append(dt / 1e6)
            ok += result.ok
    return np.array(times), ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="timed frames per case (>= 500)")
    parser.add_argument("--distinct", type=int, default=24, help="distinct rendered frames")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    poses = trajectory(args.distinct)
    rows, figures = [], {}
    for binning in (4, 1):
        images = [render(p, binning, seed) for seed, p in enumerate(poses)]
        w, h = 2592 // binning, 1944 // binning
        jpeg = [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1] for im in images]
        t0 = time.perf_counter()
        for _ in range(5):
            for buf in jpeg:
                cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        decode_ms = (time.perf_counter() - t0) / (5 * len(jpeg)) * 1e3
        for roi in (True, False):
            times, ok = run(images, poses, binning, roi, args.frames)
            med, p99 = float(np.median(times)), float(np.percentile(times, 99))
            path = "region of interest" if roi else "whole frame"
            rows.append((f"{w}x{h}", path, len(times), ok, med, p99, float(times.max()), decode_ms))
            key = f"{w}"
            if roi:
                figures[f"median_ms_{key}"] = med
                figures[f"p99_ms_{key}"] = p99
            else:
                figures[f"fullframe_median_ms_{key}"] = med
                figures[f"fullframe_p99_ms_{key}"] = p99
            figures[f"detected_fraction_{key}{'' if roi else '_fullframe'}"] = ok / len(times)
        figures[f"jpeg_decode_ms_{w}"] = decode_ms

    print("Detection + moments per frame (VisionPipeline.process), one core, OpenCV threads 1")
    header = f"{'image':>10} {'path':>19} {'frames':>6} {'found':>6} {'median ms':>9}"
    print(header + f" {'p99 ms':>7} {'max ms':>7} {'JPEG decode ms':>14}")
    for size, path, n, ok, med, p99, mx, dec in rows:
        print(
            f"{size:>10} {path:>19} {n:>6} {ok:>6} {med:>9.3f} {p99:>7.3f} {mx:>7.3f} {dec:>14.2f}"
        )
    print("goal: median <= 1 ms at 648x486 and <= 8 ms at 2592x1944 with the region of interest")
    ordered = [
        "median_ms_648",
        "p99_ms_648",
        "median_ms_2592",
        "p99_ms_2592",
        "fullframe_median_ms_2592",
    ]
    out = {k: round(figures[k], 4) for k in ordered}
    out.update({k: round(v, 4) for k, v in figures.items() if k not in out})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
