"""`sitl camera` following the real bundled SITL process over UDP, faster than real time.

The SITL runs without its camera; one follower reads its PX4-SIH-like display link
(HIL_STATE_QUATERNION), another its GCS link's SIM_STATE (asked for at 50 Hz, stamped by
ATTITUDE). While a pymavlink client flies the vehicle (take off, then fly and turn in
OFFBOARD), both must reproduce the SITL's own truth log at the same times within the
messages' resolution, and stream frames on the SITL's clock whose discs sit where the SITL's
camera model projects the target for the SITL's pose at that time. A truth that stops is
logged and stops the frames; none is made from the stale truth.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from flightcheck import assert_converged_safely
from flightlib import PAPER_TARGET, PROFILE, fly
from mavclient import PX4_AUTO_LOITER, PX4_OFFBOARD, MavClient, gcs_connection
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import (
    FollowerProcess,
    free_instance,
    json_event,
    running_sitl,
    start_camera_follower,
)

from sitl.camera.pinhole import inside_image, intrinsics, project_points
from sitl.camera.protocol import Frame, FrameAssembler
from sitl.config import load_sitl_config
from sitl.judge import judge
from sitl.truthlog import read_truth_log

pytestmark = pytest.mark.integration

SPEED = 2.0
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
HALF_STEP_N = 0.5e-7 * math.radians(1) * 6_378_137.0  # half a degE7 of latitude: 5.6 mm
HALF_STEP_E = HALF_STEP_N * math.cos(math.radians(47.397742))  # ... of longitude: 3.8 mm


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FrameReceiver:
    """Collects the frames sent to 127.0.0.1:``port`` in a thread."""

    def __init__(self, port: int) -> None:
        self.frames: list[tuple[float, Frame]] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self._sock.bind(("127.0.0.1", port))
        self._sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assembler = FrameAssembler()
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                continue
            frame = assembler.add(data)
            if frame is not None:
                self.frames.append((time.monotonic(), frame))

    def wait_for(self, count: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while len(self.frames) < count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(self.frames)} frames of {count} within {timeout} s")
            time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()


def image_of(frame: Frame) -> np.ndarray:
    if frame.raw_width:
        return np.frombuffer(frame.payload, np.uint8).reshape(-1, frame.raw_width)
    return cv2.imdecode(np.frombuffer(frame.payload, np.uint8), cv2.IMREAD_GRAYSCALE)


def blobs(image: np.ndarray) -> np.ndarray:
    """Centroids (K, 2) (col, row) of the bright discs (the ground is never above 125)."""
    _, _, stats, centroids = cv2.connectedComponentsWithStats((image > 170).astype(np.uint8))
    return centroids[1:][stats[1:, cv2.CC_STAT_AREA] >= 12]


def stream_for(client: MavClient, sim_seconds: float, send) -> None:
    """Call ``send()`` at about 20 Hz of sim time for ``sim_seconds``."""
    start = client.recv("ATTITUDE").time_boot_ms
    next_send = start
    while True:
        msg = client.recv("ATTITUDE")
        if msg.time_boot_ms >= next_send:
            send()
            next_send = msg.time_boot_ms + 50
        if msg.time_boot_ms - start >= sim_seconds * 1000:
            return


def fly_takeoff_and_turn(client: MavClient) -> None:
    """Arm, take off to 3 m, then fly north-west at 0.36 m/s turning at 0.4 rad/s."""
    client.wait_heartbeat()
    assert client.arm() == ACCEPTED
    assert client.takeoff() == ACCEPTED
    client.recv("LOCAL_POSITION_NED", timeout=30, cond=lambda m: m.z < -2.9)
    client.wait_mode(PX4_AUTO_LOITER, timeout=20)
    stream_for(client, 1.0, lambda: client.send_velocity(0.3, -0.2, 0.0, 0.4))
    assert client.set_mode(PX4_OFFBOARD) == ACCEPTED
    stream_for(client, 3.0, lambda: client.send_velocity(0.3, -0.2, 0.0, 0.4))


def truth_errors(follower_csv: Path, sitl_csv: Path) -> dict[str, float]:
    """Largest |follower - SITL| per column, the SITL's log interpolated to the follower's rows."""
    ours = {k: np.asarray(v) for k, v in read_truth_log(follower_csv).items()}
    ref = {k: np.asarray(v) for k, v in read_truth_log(sitl_csv).items()}
    t = ours["t"]
    assert t[0] >= ref["t"][0] and t[-1] <= ref["t"][-1] + 1e-9
    out = {}
    for col in ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "p", "q", "r"):
        out[col] = float(np.abs(ours[col] - np.interp(t, ref["t"], ref[col])).max())
    yaw_ref = np.interp(t, ref["t"], np.unwrap(ref["yaw"]))
    out["yaw"] = float(np.abs((ours["yaw"] - yaw_ref + math.pi) % (2 * math.pi) - math.pi).max())
    return out


def disarmed_heard(follower: FollowerProcess) -> bool:
    """The follower has reported the followed vehicle disarmed (its truth rows carry it)."""
    status = json_event(list(follower.lines), "status")
    return status is not None and status["armed"] == 0


def check_modes(follower_csv: Path, sitl_csv: Path) -> None:
    """The mode columns take the SITL's values once heard (late by up to a HEARTBEAT period)."""
    ours = read_truth_log(follower_csv)
    ref = read_truth_log(sitl_csv)
    for col in ("armed", "custom_mode", "landed_state"):
        heard = [v for v in ours[col] if v != -1]
        assert heard, f"{col} never heard"
        assert set(heard) <= set(ref[col]), col
        # The last value heard: the SITL's within a HEARTBEAT period (1 s sim) before.
        t_last = ours["t"][-1]
        recent = {v for t, v in zip(ref["t"], ref[col], strict=True) if t_last - 1.1 <= t <= t_last}
        assert heard[-1] in recent, (col, heard[-1], recent)
    assert 1.0 in ours["armed"] and 0.0 in ours["armed"]  # saw the arming


def check_frames(receiver: FrameReceiver, sitl_csv: Path) -> int:
    """Every frame is on the SITL's clock and its discs sit where the SITL's camera projects the
    target for the SITL's pose at the frame's capture time. Returns the frames compared."""
    cfg = load_sitl_config(PROFILE)
    cam, points = cfg.camera, np.array(cfg.target.points_m)
    fx = intrinsics(cam)[0]
    ref = {k: np.asarray(v) for k, v in read_truth_log(sitl_csv).items()}
    numbers = [f.frame_number for _, f in receiver.frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    compared = 0
    for _, frame in receiver.frames:
        # Capture times: the camera's 10 Hz schedule on the SITL's clock, inside its run.
        assert frame.capture_time_us % 100_000 == 0, frame.capture_time_us
        t = frame.capture_time_us * 1e-6
        assert ref["t"][0] <= t <= ref["t"][-1] + 1e-6
        pos = [np.interp(t, ref["t"], ref[c]) for c in ("x", "y", "z")]
        q = np.array([np.interp(t, ref["t"], ref[c]) for c in ("qw", "qx", "qy", "qz")])
        px, depth = project_points(points, pos, q / np.linalg.norm(q), cam)
        image = image_of(frame)
        assert image.shape == (486, 648)
        if -pos[2] < 1.5 or not inside_image(px, depth, cam).all():
            continue
        margin = np.minimum.reduce([px[:, 0], 647 - px[:, 0], px[:, 1], 485 - px[:, 1]])
        if margin.min() < 10:
            continue
        found = blobs(image)
        assert len(found) == 4, (t, found)
        err = np.linalg.norm(found[None, :, :] - px[:, None, :], axis=2).min(axis=1)
        # degE7 quantization (and SIM_STATE's 1 ms stamps) seen from the nearest point.
        tol = fx * (HALF_STEP_N + 0.002) / depth.min() + 0.3
        assert err.max() < tol, (t, err, tol)
        compared += 1
    return compared


def test_followers_reproduce_the_sitls_truth_and_camera(tmp_path: Path) -> None:
    n = free_instance()
    status_port, sim_frames = free_udp_port(), free_udp_port()
    sitl_csv, hil_csv, sim_csv = tmp_path / "sitl.csv", tmp_path / "hil.csv", tmp_path / "sim.csv"
    hil_rx, sim_rx = FrameReceiver(5600 + n), FrameReceiver(sim_frames)
    followers: list[FollowerProcess] = []
    try:
        with running_sitl(
            # A truth row per physics step: the display link's ticks are rows, not interpolated.
            "--no-camera", "--truth-log", str(sitl_csv), "--truth-rate", "250",
            "--set", f"mavlink.gcs_remote=127.0.0.1:{status_port}",
            speed=SPEED, instance=n,
        ) as sitl:  # fmt: skip
            assert sitl.ready["display"] == f"udp {19450 + n} -> 127.0.0.1:{19410 + n}"
            followers.append(
                start_camera_follower(
                    "--follow",
                    "udpin://127.0.0.1:19410",
                    "--source",
                    "px4_sih",
                    "--status",
                    f"udpin://127.0.0.1:{status_port - n}",
                    "--instance",
                    str(n),
                    "--truth-log",
                    str(hil_csv),
                )
            )
            followers.append(
                start_camera_follower(
                    "--follow",
                    "udpout://127.0.0.1:18570",
                    "--source",
                    "sim_state",
                    "--instance",
                    str(n),
                    "--truth-log",
                    str(sim_csv),
                    "--set",
                    f"camera.frame_port={sim_frames - n}",
                )
            )
            client = MavClient(sitl.api_port, sitl.system_id)
            try:
                fly_takeoff_and_turn(client)
            finally:
                client.close()
            summaries = [f.stop() for f in followers]
    finally:
        for f in followers:
            f.stop()
        hil_rx.close()
        sim_rx.close()
    hil, sim = summaries
    assert hil is not None and sim is not None
    assert hil["sample_rate_hz"] == pytest.approx(25.0, rel=0.05), hil
    assert sim["requests_sent"] >= 1 and sim["unstamped_samples"] <= 1, sim
    sim_t = np.asarray(read_truth_log(sim_csv)["t"])
    assert np.median(np.diff(sim_t[len(sim_t) // 2 :])) == pytest.approx(0.02, abs=0.0011)

    # (a) the truth: position within the degE7 / mm steps plus the stamp's resolution (1 us
    # for HIL_STATE_QUATERNION, 1 ms of ATTITUDE.time_boot_ms for SIM_STATE) at the speed
    # flown; velocity within HIL_STATE_QUATERNION's cm/s steps (plus the stamp at the
    # largest acceleration).
    ref = read_truth_log(sitl_csv)
    speed = {c: float(np.abs(ref[c]).max()) for c in ("vx", "vy", "vz")}
    accel = max(float(np.abs(np.diff(ref[c]) / np.diff(ref["t"])).max()) for c in speed)
    for csv, stamp_s, step in ((hil_csv, 1e-6, 0.005), (sim_csv, 1e-3, 0.0)):
        vel_tol = step + stamp_s * accel + 0.001
        err = truth_errors(csv, sitl_csv)
        assert err["x"] < HALF_STEP_N + stamp_s * speed["vx"] + 5e-4, (csv.name, err)
        assert err["y"] < HALF_STEP_E + stamp_s * speed["vy"] + 5e-4, (csv.name, err)
        assert err["z"] < 0.0005 + stamp_s * speed["vz"] + 5e-4, (csv.name, err)
        assert max(err["vx"], err["vy"], err["vz"]) < vel_tol, (csv.name, err)
        assert max(err["roll"], err["pitch"], err["yaw"]) < 1e-3, (csv.name, err)
        assert max(err["p"], err["q"], err["r"]) < 0.05, (csv.name, err)
    check_modes(hil_csv, sitl_csv)
    check_modes(sim_csv, sitl_csv)
    yaw = np.unwrap(read_truth_log(hil_csv)["yaw"])
    assert yaw.max() - yaw.min() > 1.0  # it did turn: the attitude was exercised

    # (b) the frames, as the SITL's camera would have made them.
    for rx, summary in ((hil_rx, hil), (sim_rx, sim)):
        assert len(rx.frames) >= 0.9 * summary["frames_sent"] > 0, summary
        assert check_frames(rx, sitl_csv) >= 10
        assert summary["frames_skipped"] <= 1  # the first frame time precedes the first sample
        assert summary["capture_to_sample_ms"]["max"] < 41.0, summary
    rows = read_truth_log(hil_csv)
    assert rows["frame_number"][-1] == pytest.approx(hil_rx.frames[-1][1].frame_number, abs=1)


def test_lost_truth_is_logged_and_frames_stop(tmp_path: Path) -> None:
    """SIM_STATE switched off mid-flight (the clock still flows), then the SITL killed."""
    n = free_instance()
    truth = tmp_path / "follow.csv"
    rx = FrameReceiver(5600 + n)
    mpegts = f"udp://127.0.0.1:{free_udp_port()}"
    follower = None
    try:
        with running_sitl("--no-camera", scenario="paper", speed=SPEED, instance=n) as sitl:
            follower = start_camera_follower(
                "--follow", "udpout://127.0.0.1:18570", "--source", "sim_state",
                "--instance", str(n), "--truth-log", str(truth), "--truth-timeout", "0.5",
                "--set", f"camera.mpegts_url={mpegts}",
            )  # fmt: skip
            rx.wait_for(5, timeout=30)
            gcs = gcs_connection(n)
            try:
                gcs.mav.command_long_send(
                    sitl.system_id, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavlink.MAVLINK_MSG_ID_SIM_STATE, -1, 0, 0, 0, 0, 0,
                )  # fmt: skip
                wait_line(follower, "no truth for 0.5 s", 10)
                count = len(rx.frames)
                time.sleep(0.3)
                assert len(rx.frames) == count  # no frame from the stale truth
                # The follower asks again for what stopped; the frames come back.
                wait_line(follower, "truth resumed", 10)
                rx.wait_for(count + 5, timeout=10)
            finally:
                gcs.close()
        # The SITL is gone: truth lost again, and no frame after its last truth.
        wait_line(follower, "no truth for 0.5 s", 10, nth=2)
        count = len(rx.frames)
        time.sleep(0.5)
        assert len(rx.frames) == count
        summary = follower.stop()
    finally:
        if follower is not None:
            follower.stop()
        rx.close()
    assert summary is not None
    assert summary["truth_lost"] == 2 and summary["requests_sent"] >= 2, summary
    assert summary["mpegts_frames"] == summary["frames_rendered"] > 0, summary
    # No frame's capture time falls in the hole of the truth: each has truth around it.
    t = np.asarray(read_truth_log(truth)["t"])
    gaps = np.flatnonzero(np.diff(t) > 0.5)
    assert len(gaps) == 1, np.diff(t).max()
    hole = (t[gaps[0]], t[gaps[0] + 1])
    captures = np.array([f.capture_time_us * 1e-6 for _, f in rx.frames])
    assert not ((captures > hole[0] + 1e-6) & (captures < hole[1] - 1e-6)).any(), hole
    assert captures.max() <= t[-1] + 1e-6
    assert summary["frames_skipped"] >= 1  # the frame due at the resumption was inside the hole


def wait_line(proc: FollowerProcess, text: str, timeout: float, nth: int = 1) -> None:
    deadline = time.monotonic() + timeout
    while sum(text in line for line in proc.lines) < nth:
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {text!r} (x{nth}) in:\n" + "\n".join(proc.lines[-20:]))
        time.sleep(0.02)


def test_python_m_sitl_camera_reports_a_bad_url(tmp_path: Path) -> None:
    import subprocess
    import sys

    from flightlib import ROOT

    out = subprocess.run(
        [sys.executable, "-m", "sitl", "camera", "--profile", "config/sitl.yaml",
         "--follow", "tcp://127.0.0.1:5760", "--source", "sim_state"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "--follow" in out.stderr and "tcp://127.0.0.1:5760" in out.stderr
    assert json_event(out.stdout.splitlines(), "ready") is None


@pytest.mark.slow
def test_companion_converges_with_the_follower_as_its_camera(tmp_path: Path) -> None:
    """The paper scenario: `companion run` flies the SITL (no camera of its own) on the frames
    of `sitl camera` following the display link, judged on the follower's truth log, as a
    flight against PX4 SIH would be; the SITL's own truth log agrees with the verdict."""
    res = fly(
        tmp_path,
        speed=SPEED,
        timeout_s=150,
        camera_follow=("--follow", "udpin://127.0.0.1:19410", "--source", "px4_sih",
                       "--origin", "47.397742,8.545594,0"),
    )  # fmt: skip
    assert res.companion_exit == 0, res.notes
    assert_converged_safely(res)
    cam = res.camera
    assert cam is not None and cam["truth_lost"] == 0 and cam["frames_sent"] >= 50, cam
    # The same flight judged on the SITL's own truth: the same pose to the degE7 steps.
    v = res.verdict
    assert v is not None
    ref = judge(
        tmp_path / "truth_sitl.csv", tmp_path / "flight.csv",
        (v.servo_start_s, v.servo_end_s), v.t_converge_s, PAPER_TARGET,
    )  # fmt: skip
    assert abs(ref.final_pose_error_m - v.final_pose_error_m) < 0.01
    assert abs(ref.min_edge_px - v.min_edge_px) < 2.0
