#!/usr/bin/env python3
"""Do the SITL's MPEG-TS PTS give the capture times, and how well does the companion use them?

Runs the SITL (paper scenario, hovering) with its MPEG-TS stream on, and reads that stream the
way ``VideoCaptureSource`` does: ``cv2.VideoCapture(udp://...)``, the arrival time on the
autopilot clock (the companion's own MAVLink link) when ``read()`` returns, and
``CAP_PROP_POS_MSEC``. The truth is the SITL's JPEG stream: every frame's number and capture
time (simulation time = the autopilot clock). Frames of the two streams are matched by hiding
the target at random moments (a SITL test hook) and finding the one shift of frame numbers that
makes the visible/hidden pattern of both agree.

Prints, per stream: how the PTS step and track the true capture time, the latency
(arrival - true capture) and its jitter, arrival - PTS, and the capture-time error of the two
ways of stamping, after the first seconds: on arrival minus the best fixed latency (the
median), and from the PTS (``StreamClock``, with ``min_latency`` the measured minimum).
``--load`` adds a thread that keeps the GIL busy, as the companion's vision and solver threads
do. Last line: one JSON object.

Run: ``PYTHONPATH=. .venv/bin/python scripts/bench_stream_clock.py [--speed 1] [--seconds 40]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import PROFILE, ROOT, _Proc, free_instance
from pymavlink.dialects.v20 import common as mavlink

from companion.link.config import with_instance
from companion.link.factory import make_link
from companion.profile import load_profile
from companion.vision.frame import WireFrame
from companion.vision.frame_protocol import FrameReassembler
from companion.vision.stream_clock import StreamClock

SETTLE_S = 5.0  # the estimator's first seconds (window still filling) are left out of its error
BRIGHT = 170  # grey level of the target's discs (the ground is darker)
MIN_BRIGHT_PX = 40  # this many bright pixels: the target is in the frame


def visible(image: np.ndarray) -> bool:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return int(np.count_nonzero(grey > BRIGHT)) >= MIN_BRIGHT_PX


@dataclass
class Recording:
    """Per MPEG-TS frame: arrival (autopilot us), PTS (us), target visible; per JPEG frame
    number: capture time (autopilot us), target visible."""

    arrival_us: list[int] = field(default_factory=list)
    pts_us: list[int] = field(default_factory=list)
    seen: list[bool] = field(default_factory=list)
    truth: dict[int, tuple[int, bool]] = field(default_factory=dict)
    jpeg_latency_us: list[int] = field(default_factory=list)  # arrival - capture, JPEG stream


def read_jpeg(
    sock: socket.socket, clock, rec: Recording, stop: threading.Event, sensor_px: tuple[int, int]
) -> None:
    """The UDP frame stream (JPEG or raw rows, as the profile sends it), decoded as the
    companion decodes it."""
    reassembler = FrameReassembler()
    while not stop.is_set():
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        frame = reassembler.feed(data)
        if frame is not None:
            arrival = clock()
            if arrival:
                rec.jpeg_latency_us.append(arrival - frame.capture_time_us)
            wire = WireFrame(
                frame.payload,
                frame.frame_number,
                frame.capture_time_us,
                sensor_px,
                raw_width=frame.raw_width,
                raw_colour=frame.colour,
            )
            rec.truth[frame.frame_number] = (frame.capture_time_us, visible(wire.decoded().image))


def read_mpegts(url: str, clock, rec: Recording, stop: threading.Event) -> None:
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 10000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 5000]
    cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
    try:
        while not stop.is_set() and cap.isOpened():
            ok, image = cap.read()
            arrival = clock()  # what VideoCaptureSource does right after read()
            if not ok:
                break
            rec.arrival_us.append(int(arrival or 0))
            rec.pts_us.append(round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1000))
            rec.seen.append(visible(image))
    finally:
        cap.release()


def busy(stop: threading.Event) -> None:
    while not stop.is_set():
        sum(i * i for i in range(20000))  # pure Python: holds the GIL between switches


def toggle_target(n: int, seconds: float, stop: threading.Event, seed: int = 1) -> None:
    """Hide the target for 0.3..1.2 s every 1.5..4 s of wall time (SITL hook, GCS link)."""
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{18570 + n}", source_system=250, source_component=190
    )
    rng = np.random.default_rng(seed)
    end = time.monotonic() + seconds
    try:
        while not stop.is_set() and time.monotonic() < end:
            for hide, low, high in ((0, 1.5, 4.0), (1, 0.3, 1.2)):
                gcs.mav.command_long_send(1 + n, 100, mavlink.MAV_CMD_USER_1, 0, hide, *[0] * 6)
                stop.wait(rng.uniform(low, high))
    finally:
        gcs.mav.command_long_send(1 + n, 100, mavlink.MAV_CMD_USER_1, 0, 0, *[0] * 6)
        gcs.close()


async def record(n: int, speed: float, seconds: float, load: bool) -> Recording:
    profile = load_profile(PROFILE)
    link = make_link(with_instance(profile.link, n))
    await link.connect()
    rec = Recording()
    stop = threading.Event()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    sock.bind(("127.0.0.1", 5600 + n))
    sock.settimeout(0.2)
    threads = [
        threading.Thread(
            target=read_jpeg,
            args=(sock, link.autopilot_time_us, rec, stop, profile.camera.sensor_px),
            daemon=True,
        ),
        threading.Thread(
            target=read_mpegts,
            args=(f"udp://127.0.0.1:{5700 + n}", link.autopilot_time_us, rec, stop),
            daemon=True,
        ),
        threading.Thread(target=toggle_target, args=(n, seconds / speed, stop), daemon=True),
    ]
    if load:
        threads.append(threading.Thread(target=busy, args=(stop,), daemon=True))
    for t in threads:
        t.start()
    try:
        await asyncio.sleep(seconds / speed)
    finally:
        stop.set()
        for t in threads:
            await asyncio.to_thread(t.join, 6.0)
        sock.close()
        await link.close()
    return rec


def match_frames(rec: Recording, period_us: int) -> tuple[np.ndarray, int, int]:
    """JPEG frame number of every MPEG-TS frame: n = n0 + round(pts / period), n0 being the
    shift under which the hidden/visible patterns agree. Returns (numbers, mismatches at the
    best shift, mismatches at the second best)."""
    index = np.round(np.array(rec.pts_us) / period_us).astype(int)
    numbers = np.array(sorted(rec.truth))
    seen = np.array(rec.seen)
    scores = []
    for n0 in range(numbers[0] - index[0] - 50, numbers[-1] - index[-1] + 50):
        n = index + n0
        known = np.isin(n, numbers)
        if known.sum() < 0.8 * len(n):
            continue
        truth = np.array([rec.truth[k][1] for k in n[known]])
        scores.append((int(np.count_nonzero(truth != seen[known])), n0))
    scores.sort()
    return index + scores[0][1], scores[0][0], scores[1][0] if len(scores) > 1 else -1


def stats_ms(x: np.ndarray) -> tuple[float, float, float, float, float]:
    """min, median, p95, max, std in ms of values in us."""
    return tuple(  # type: ignore[return-value]
        round(float(v) / 1e3, 2)
        for v in (x.min(), np.median(x), np.percentile(x, 95), x.max(), x.std())
    )


def analyse(rec: Recording, period_us: int) -> dict:
    numbers, mismatches, runner_up = match_frames(rec, period_us)
    keep = np.isin(numbers, list(rec.truth))
    arrival = np.array(rec.arrival_us)[keep]
    pts = np.array(rec.pts_us)[keep]
    capture = np.array([rec.truth[k][0] for k in numbers[keep]])
    steps = np.diff(np.array(rec.pts_us))
    latency = arrival - capture
    pts_track = capture - pts  # constant if the PTS are the capture times
    via_pts = arrival - pts
    floor = int(latency.min())
    clock = StreamClock(floor)
    est = np.array(
        [clock.stamp(int(p), int(a)).capture_us for p, a in zip(pts, arrival, strict=True)]
    )
    settled = arrival >= arrival[0] + SETTLE_S * 1e6
    err_pts = (est - capture)[settled]
    err_arrival = latency[settled] - np.median(latency[settled])
    return {
        "frames": len(rec.pts_us),
        "frames_matched": int(keep.sum()),
        "pts_steps_not_one_period": int(np.count_nonzero(steps != period_us)),
        "match_mismatches": mismatches,
        "match_runner_up_mismatches": runner_up,
        "pts_vs_capture_ptp_ms": round(float(np.ptp(pts_track)) / 1e3, 3),
        "jpeg_latency_ms": stats_ms(np.array(rec.jpeg_latency_us)),
        "latency_ms": stats_ms(latency),
        "arrival_minus_pts_ms": stats_ms(via_pts - via_pts.min() + floor),
        "arrival_stamp_err_ms": stats_ms(err_arrival),
        "pts_stamp_err_ms": stats_ms(err_pts),
        "stream_clock_resets": clock.resets,
        "stream_clock_gave_up": clock.gave_up,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=1.0, help="SITL speed-up")
    ap.add_argument("--seconds", type=float, default=40.0, help="simulated seconds recorded")
    ap.add_argument("--load", action="store_true", help="keep the GIL busy in another thread")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_stream_clock")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    n = free_instance()
    rate_hz = float(yaml.safe_load(PROFILE.read_text())["sitl"]["camera"]["frame_rate_hz"])
    sitl = _Proc(
        "sitl",
        [
            sys.executable, "-m", "sitl", "--profile", str(PROFILE), "--scenario", "paper",
            "--speed", str(args.speed), "--instance", str(n),
            "--set", "camera.mpegts_url=udp://127.0.0.1:5700",
        ],
        args.out / "sitl.out",
        echo=False,
    )  # fmt: skip
    if not sitl.ready.wait(30):
        sitl.stop()
        print("SITL did not start:\n" + "\n".join(sitl.lines[-20:]), file=sys.stderr)
        return 1
    try:
        rec = asyncio.run(record(n, args.speed, args.seconds, args.load))
    finally:
        sitl.stop()
    res = analyse(rec, round(1e6 / rate_hz))
    res = {"speed": args.speed, "load": args.load, "frame_rate_hz": rate_hz, **res}
    print(f"SITL MPEG-TS at {rate_hz:g} Hz, speed {args.speed:g}, GIL load {args.load}")
    print(
        f"frames decoded {res['frames']}, matched to JPEG frame numbers {res['frames_matched']}"
        f" (hidden/visible mismatches {res['match_mismatches']}, next best shift"
        f" {res['match_runner_up_mismatches']}); PTS steps other than one period:"
        f" {res['pts_steps_not_one_period']}"
    )
    print(f"true capture - PTS: peak-to-peak {res['pts_vs_capture_ptp_ms']} ms")
    print(f"{'ms (autopilot clock)':<36}{'min':>8}{'median':>8}{'p95':>8}{'max':>8}{'std':>8}")
    for key, label in (
        ("jpeg_latency_ms", "JPEG stream: arrival - capture"),
        ("latency_ms", "latency: arrival - true capture"),
        ("arrival_minus_pts_ms", "arrival - PTS (+ const)"),
        ("arrival_stamp_err_ms", f"stamp error: arrival (after {SETTLE_S:g} s)"),
        ("pts_stamp_err_ms", f"stamp error: PTS (after {SETTLE_S:g} s)"),
    ):
        print(f"{label:<36}" + "".join(f"{v:>8}" for v in res[key]))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
