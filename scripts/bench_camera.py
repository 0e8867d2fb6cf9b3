"""Per-stage cost of one SITL camera frame: ground warp, discs, blur, noise, JPEG, UDP send.

Renders frames along a descent from the paper's start pose (3 m, tilting up to 0.2 rad, yawing)
at 648x486 (binning 4) and 2592x1944 (binning 1) with the profile's noise and JPEG quality,
and prints the median and 95th percentile of each stage in ms. The budget of issue 2 is
render + noise + JPEG <= 2.5 ms at 648x486. The last line is one JSON object:
``{"648x486": {"<stage>_ms": median, ..., "total_ms": ..., "total_p95_ms": ..., "jpeg_kb": ...,
"datagrams": ..., "frames": n}, "2592x1944": {...}, "budget_ms": 2.5, "within_budget": bool}``.

Run: ``PYTHONPATH=. .venv/bin/python scripts/bench_camera.py [--frames 300] [--blur 0]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import socket
import time

import numpy as np

from sitl.camera.pinhole import quaternion_from_euler
from sitl.camera.protocol import encode_frame_datagrams
from sitl.camera.render import CameraRenderer
from sitl.camera.stream import FrameStreamer, MpegTsStreamer, encode_jpeg
from sitl.config import CameraConfig, TargetConfig

BUDGET_MS = 2.5
STAGES = ("ground", "discs", "blur", "noise", "jpeg", "send", "streamer", "mpegts")


def trajectory(count: int) -> list[tuple[tuple[float, float, float], np.ndarray]]:
    """Poses (NED position m, quaternion) from (-1, -0.6, -3) toward (0, 0, -1), tilting."""
    poses = []
    for k in range(count):
        a = k / max(count - 1, 1)
        position = (-1.0 + a, -0.6 + 0.6 * a, -3.0 + 2.0 * a)
        roll = 0.2 * math.sin(2 * math.pi * 3 * a)
        pitch = 0.2 * math.cos(2 * math.pi * 2 * a)
        poses.append((position, quaternion_from_euler(roll, pitch, -0.174 * (1 - a))))
    return poses


def drain(sock: socket.socket) -> None:
    """Read everything waiting on a non-blocking socket (outside the timed sections)."""
    while True:
        try:
            sock.recv(65536)
        except BlockingIOError:
            return


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench(cam: CameraConfig, frames: int) -> dict[str, float]:
    renderer = CameraRenderer(cam, TargetConfig())
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 1024 * 1024)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    cam = dataclasses.replace(cam, frame_port=sink.getsockname()[1])
    streamer = FrameStreamer(cam)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8 * 1024 * 1024)
    # Nobody reads the MPEG-TS port: only the writer's encode + send is measured.
    mpegts = MpegTsStreamer(f"udp://127.0.0.1:{free_udp_port()}", cam.frame_rate_hz, renderer.size)
    times: dict[str, list[float]] = {s: [] for s in STAGES}
    sizes, datagrams = [], []
    poses = trajectory(frames)
    renderer.render(0.0, *poses[0])  # warm-up: caches, first-call allocations
    try:
        for k, (position, q) in enumerate(poses):
            t = 0.1 * k
            frame = renderer.render(t, position, q)
            for stage, seconds in renderer.last_stage_s.items():
                times[stage].append(seconds)
            t0 = time.perf_counter()
            jpeg = encode_jpeg(frame.image, cam.jpeg_quality)
            t1 = time.perf_counter()
            packets = encode_frame_datagrams(k, round(t * 1e6), jpeg)
            for packet in packets:
                sender.sendto(packet, sink.getsockname())
            t2 = time.perf_counter()
            drain(sink)
            # The same frame through the SITL's own streamer: JPEG + datagrams + sendto.
            t3 = time.perf_counter()
            streamer.submit(t, frame)
            streamer.poll(t)
            t4 = time.perf_counter()
            mpegts.write(frame.image)
            t5 = time.perf_counter()
            drain(sink)
            times["jpeg"].append(t1 - t0)
            times["send"].append(t2 - t1)
            times["streamer"].append(t4 - t3)
            times["mpegts"].append(t5 - t4)
            sizes.append(len(jpeg))
            datagrams.append(len(packets))
    finally:
        mpegts.close()
        streamer.close()
        sender.close()
        sink.close()
    if streamer.frames_sent != frames:
        raise RuntimeError(f"streamer sent {streamer.frames_sent} of {frames} frames")
    result = {f"{s}_ms": float(np.median(times[s]) * 1e3) for s in STAGES}
    result.update({f"{s}_p95_ms": float(np.percentile(times[s], 95) * 1e3) for s in STAGES})
    total = np.sum([times[s] for s in ("ground", "discs", "blur", "noise", "jpeg")], axis=0)
    result["total_ms"] = float(np.median(total) * 1e3)
    result["total_p95_ms"] = float(np.percentile(total, 95) * 1e3)
    result["jpeg_kb"] = float(np.median(sizes) / 1e3)
    result["datagrams"] = float(np.median(datagrams))
    result["frames"] = frames
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames at 648x486")
    parser.add_argument("--full-frames", type=int, default=30, help="frames at 2592x1944")
    parser.add_argument("--blur", type=float, default=0.0, help="blur sigma (binned px)")
    args = parser.parse_args()
    base = dataclasses.replace(CameraConfig(), blur_sigma_px=args.blur)
    results = {
        "648x486": bench(dataclasses.replace(base, binning=4), args.frames),
        "2592x1944": bench(
            dataclasses.replace(base, binning=1, blur_sigma_px=4 * args.blur), args.full_frames
        ),
    }
    print(
        f"camera frame cost, noise_std {base.noise_std}, JPEG quality {base.jpeg_quality}, "
        f"blur {args.blur} px (median / p95, ms)"
    )
    print(f"{'stage':<10}" + "".join(f"{name:>22}" for name in results))
    for stage in (*STAGES, "total"):
        row = "".join(
            f"{r[f'{stage}_ms']:>12.3f} / {r[f'{stage}_p95_ms']:>7.3f}" for r in results.values()
        )
        print(f"{stage:<10}{row}")
    print(f"{'JPEG KB':<10}" + "".join(f"{r['jpeg_kb']:>22.1f}" for r in results.values()))
    print(f"{'datagrams':<10}" + "".join(f"{r['datagrams']:>22.0f}" for r in results.values()))
    print("total = ground + discs + blur + noise + jpeg; send = datagrams + sendto;")
    print("streamer = FrameStreamer.submit + poll of the same frame (jpeg + send);")
    print("mpegts = MpegTsStreamer.write (mp4v, MPEG-TS over UDP), optional, not in total")
    within = results["648x486"]["total_ms"] <= BUDGET_MS
    print(f"648x486 budget {BUDGET_MS} ms: {'met' if within else 'MISSED'} (median)")
    print(json.dumps({**results, "budget_ms": BUDGET_MS, "within_budget": within}))


if __name__ == "__main__":
    main()
