#!/usr/bin/env python3
"""Cost and lag of ``sitl camera`` following the bundled SITL, beside the SITL's own camera.

Runs the SITL at real time hovering (``paper`` scenario), once with its own camera (the
baseline) and then with ``--no-camera`` and the follower on its display link
(HIL_STATE_QUATERNION, 25 Hz) and on its GCS link (SIM_STATE, asked for at 50 Hz), each for
``--seconds``. A receiver here takes the frames and a listener on the GCS link maps local time
to the autopilot's clock (the newest ATTITUDE.time_boot_ms, least delayed in a 2 s window), so
every frame's age at arrival is measured on the clock its capture time is on.

Per row: frames received; the follower's render and send cost per frame and its whole CPU per
frame (parsing, truth log included); ``capture->sample``: autopilot ms from a frame's capture
time to the truth sample that let it be made (the wait interpolation costs); ``sample->sent``:
local ms from that sample's arrival to the frame handed to the socket; ``capture->arrival``:
autopilot ms from capture to arrival here (what a companion's camera stage sees).
The last line is one JSON object: {"sitl_camera": {...}, "px4_sih": {...}, "sim_state": {...}}.

Run: ``PYTHONPATH=. .venv/bin/python scripts/bench_camera_follow.py [--seconds 20]``.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import PROFILE, _Proc, free_instance
from pymavlink.dialects.v20 import common as mavlink

from sitl.camera.protocol import FrameAssembler

CLOCK_WINDOW_S = 2.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Recorder:
    """Frames on one port and the autopilot clock on another, each in its own thread."""

    def __init__(self, frame_port: int, clock_port: int) -> None:
        self.frames: list[tuple[float, int]] = []  # (local arrival s, capture_time_us)
        self.clock: list[tuple[float, float]] = []  # (local arrival s, time_boot_ms / 1e3)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._frames, args=(frame_port,), daemon=True),
            threading.Thread(target=self._clock, args=(clock_port,), daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _socket(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        sock.bind(("127.0.0.1", port))
        sock.settimeout(0.1)
        return sock

    def _frames(self, port: int) -> None:
        sock, assembler = self._socket(port), FrameAssembler()
        with sock:
            while not self._stop.is_set():
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                frame = assembler.add(data)
                if frame is not None:
                    self.frames.append((time.monotonic(), frame.capture_time_us))

    def _clock(self, port: int) -> None:
        sock, mav = self._socket(port), mavlink.MAVLink(None)
        mav.robust_parsing = True
        with sock:
            while not self._stop.is_set():
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                now = time.monotonic()
                for msg in mav.parse_buffer(data) or []:
                    if msg.get_type() == "ATTITUDE":
                        self.clock.append((now, msg.time_boot_ms * 1e-3))

    def ages_ms(self) -> np.ndarray:
        """Autopilot ms from each frame's capture to its arrival here."""
        clock = np.array(self.clock)
        ages = []
        for arrival, capture_us in self.frames:
            near = clock[(clock[:, 0] <= arrival) & (clock[:, 0] > arrival - CLOCK_WINDOW_S)]
            if len(near) < 5:
                continue
            offset = float(np.max(near[:, 1] - near[:, 0]))  # the least delayed ATTITUDE
            ages.append((arrival + offset - capture_us * 1e-6) * 1e3)
        return np.array(ages)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)


def run(kind: str, seconds: float, out: Path) -> dict[str, Any]:
    n = free_instance()
    clock_port = free_udp_port()
    sitl_cmd = [
        sys.executable, "-m", "sitl", "--profile", str(PROFILE), "--scenario", "paper",
        "--speed", "1", "--instance", str(n), "--set", f"mavlink.gcs_remote=127.0.0.1:{clock_port}",
    ]  # fmt: skip
    if kind != "sitl_camera":
        sitl_cmd.append("--no-camera")
    rec = Recorder(5600 + n, clock_port)
    sitl = _Proc("sitl", sitl_cmd, out / f"{kind}_sitl.out", echo=False)
    camera = None
    try:
        if not sitl.ready.wait(60):
            raise RuntimeError("SITL did not start:\n" + "\n".join(sitl.lines[-20:]))
        if kind != "sitl_camera":
            follow = (
                ("--follow", "udpin://127.0.0.1:19410", "--source", "px4_sih")
                if kind == "px4_sih"
                else ("--follow", "udpout://127.0.0.1:18570", "--source", "sim_state")
            )
            camera = _Proc("camera", [
                sys.executable, "-m", "sitl", "camera", "--profile", str(PROFILE),
                "--instance", str(n), "--origin", "47.397742,8.545594,0", *follow,
            ], out / f"{kind}_camera.out", echo=False)  # fmt: skip
            if not camera.ready.wait(60):
                raise RuntimeError("sitl camera did not start:\n" + "\n".join(camera.lines[-20:]))
        time.sleep(seconds)
    finally:
        if camera is not None:
            camera.stop()
        sitl.stop()
        rec.close()
    ages = rec.ages_ms()
    row: dict[str, Any] = {"frames": len(rec.frames), "capture_to_arrival_ms": pct(ages)}
    if camera is not None:
        summary = camera.json_event("stopped") or {}
        rendered = max(1, summary.get("frames_rendered", 0))
        row.update(
            render_ms=summary.get("render_ms"),
            send_ms=summary.get("send_ms"),
            cpu_ms_per_frame=round(1e3 * summary.get("cpu_s", 0.0) / rendered, 3),
            capture_to_sample_ms=summary.get("capture_to_sample_ms"),
            sample_to_frame_ms=summary.get("sample_to_frame_ms"),
            sample_rate_hz=summary.get("sample_rate_hz"),
            frames_skipped=summary.get("frames_skipped"),
        )
    return row


def pct(values: np.ndarray) -> dict[str, float | int]:
    if len(values) == 0:
        return {"n": 0}
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"n": len(values), "p50": round(float(p50), 2), "p95": round(float(p95), 2),
            "p99": round(float(p99), 2), "max": round(float(values.max()), 2)}  # fmt: skip


def _cell(stats: dict | None, *keys: str) -> str:
    if not stats or not stats.get("n"):
        return "-"
    return "/".join(f"{stats[k]:.1f}" for k in keys)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="wall seconds per run")
    ap.add_argument("--out", type=Path, default=Path("out/bench_camera_follow"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {kind: run(kind, args.seconds, args.out)
               for kind in ("sitl_camera", "px4_sih", "sim_state")}  # fmt: skip
    header = (
        f"{'camera':<12} {'frames':>6} {'render p50/p99':>15} {'cpu/frame':>9} "
        f"{'capture->sample p50/max':>24} {'sample->sent p50/p99':>21} "
        f"{'capture->arrival p50/p95/p99':>29}"
    )
    print(header)
    for kind, row in results.items():
        cpu = f"{row['cpu_ms_per_frame']:.1f}" if "cpu_ms_per_frame" in row else "-"
        print(
            f"{kind:<12} {row['frames']:>6} {_cell(row.get('render_ms'), 'p50', 'p99'):>15} "
            f"{cpu:>9} {_cell(row.get('capture_to_sample_ms'), 'p50', 'max'):>24} "
            f"{_cell(row.get('sample_to_frame_ms'), 'p50', 'p99'):>21} "
            f"{_cell(row['capture_to_arrival_ms'], 'p50', 'p95', 'p99'):>29}"
        )
    print("(ms; render, cpu and sample->sent local ms, the rest autopilot ms)")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
