"""``companion calibrate-lag`` (the real CLI process) against the real SITL process over UDP.

- From the ground with ``supervisor.auto``: it arms, takes off, flies its tilt and thrust
  steps in OFFBOARD and hands back. Its measured mean delays match the SITL's true step
  responses, computed here from the SITL's own vehicle and autopilot model (sitl/vehicle,
  sitl/autopilot with the profile's parameters; no MAVLink, no noise), and the truth log
  shows the vehicle in AUTO_LOITER at the end, tilted no more than the steps asked.
- Without permission to arm, a landed vehicle is refused and never armed.
- A GCS switching to POSCTL mid-calibration: the tool stops commanding at once, exits 1 and
  does not take the vehicle back.
- SIGINT mid-calibration: the vehicle is handed back (AUTO_LOITER), exit 1.

The SITL runs at 2x real time (the tool is paced on the autopilot clock; at 4x it works as
well, but a loaded two-core machine then stalls the SITL often enough to shift a step's send
time by tens of milliseconds of simulated time, see test_measured_lags_match_the_sitl) with
attitude noise 0.002 rad and velocity noise 0.01 m/s.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from flightlib import derived_profile
from mavclient import gcs_connection
from pymavlink import mavutil
from sitl_process import PROFILE, ROOT, running_sitl

from sitl.autopilot import Autopilot
from sitl.autopilot.modes import Px4Mode
from sitl.config import load_sitl_config
from sitl.truthlog import read_truth_log
from sitl.vehicle import Quadrotor, Sensors

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SPEED = 2.0
# White noise only: the estimator's drift (a PX4-like velocity bias moves the truth while the
# estimate holds) would carry the vehicle to the tool's 4 m limit before its 34 steps end, and
# what is measured here is the lag, against the SITL's own model.
NOISE = ("--set", "sensor_noise.attitude_rad=0.002", "--set", "sensor_noise.velocity_m_s=0.01",
         "--set", "estimator.enabled=false")  # fmt: skip
TILT_DEG = 3.0
OFFBOARD = Px4Mode.OFFBOARD.custom_mode
LOITER = Px4Mode.AUTO_LOITER.custom_mode
POSCTL = Px4Mode.POSCTL.custom_mode


def true_responses(tilt_rad: float, thrust_fraction: float = 0.08) -> tuple[float, float, float]:
    """(tilt mean delay, vertical-acceleration mean delay) (s), and the tilt's T2 (s^2: its
    mean delay squared less the integral of t (1 - y)), of the SITL's own model: an
    attitude setpoint step straight into its autopilot (OFFBOARD), the vehicle's true state
    at every 250 Hz physics step, mean delay = the area between the step and the response
    normalised by its settled value (what the tool measures, and the servo's attitude_lag_s
    plus actuation_delay_s)."""
    cfg = load_sitl_config(PROFILE)
    out, t2 = [], 0.0
    for kind in ("tilt", "thrust"):
        veh = Quadrotor(cfg.vehicle, (0.0, 0.0, -3.0), 0.0, hovering=True)
        ap = Autopilot(cfg.autopilot, cfg.vehicle, {}, lambda *_: None)
        sensors = Sensors(cfg.sensor_noise)
        ap.start_airborne(0.0, (0.0, 0.0, -3.0), 0.0)
        dt = 1.0 / cfg.vehicle.physics_rate_hz
        hover = veh.hover_throttle
        t, est, rows = 0.0, sensors.measure(veh), []
        t_step = 1.0
        while t < t_step + 1.0:
            on = t >= t_step - 1e-9
            roll = tilt_rad if on and kind == "tilt" else 0.0
            thrust = (
                hover / math.cos(roll) * (1 + (thrust_fraction if on and kind == "thrust" else 0))
            )
            q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
            ap.setpoint_attitude(t, 3, q, (0.0, 0.0, 0.0), thrust)
            if abs(t - 0.5) < dt / 2:
                assert ap.command_set_mode(t, 6, 0) == 0  # OFFBOARD
            motors = ap.update(t, est)
            veh.step(dt, motors, (0.0, 0.0, 0.0))
            t += dt
            est = sensors.measure(veh)
            w, x, y, z = veh.quaternion
            rows.append((t - t_step, math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                         veh.velocity_ned[2]))  # fmt: skip
        r = np.array(rows)
        after = r[:, 0] > 1e-9
        if kind == "tilt":
            y = r[:, 1]
            settled = y[r[:, 0] > 0.6].mean()
        else:
            y = np.gradient(r[:, 2], dt)  # the vertical acceleration (NED)
            y = y - y[~after][-25:].mean()
            # Its settled value before the drag of the velocity it gains bends it (0.2 s).
            settled = y[(r[:, 0] > 0.15) & (r[:, 0] < 0.25)].mean()
            after &= r[:, 0] < 0.25
        tt = np.concatenate([[0.0], r[after, 0]])
        gap = 1.0 - np.concatenate([[0.0], y[after]]) / settled
        out.append(float(np.trapezoid(gap, tt)))
        if kind == "tilt":
            t2 = out[0] ** 2 - float(np.trapezoid(tt * gap, tt))
    return out[0], out[1], t2


def calibrate(profile: Path, instance: int, log_dir: Path, *extra: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "companion", "calibrate-lag", "--profile", str(profile),
           "--instance", str(instance), "--log-dir", str(log_dir), "--tilt-deg", str(TILT_DEG),
           *extra]  # fmt: skip
    return subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen[str], timeout_s: float) -> tuple[int, dict, str]:
    """(exit status, the last line's JSON, stderr) of a finished tool."""
    out, err = proc.communicate(timeout=timeout_s)
    lines = out.strip().splitlines()
    assert lines, err
    return proc.returncode, json.loads(lines[-1]), err


def truth_rows(path: Path) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in read_truth_log(path).items()}


def wait_for_offboard(truth: Path, proc: subprocess.Popen[str], after_s: float) -> None:
    """Until the truth log shows OFFBOARD for ``after_s`` simulated seconds."""
    deadline = time.monotonic() + 60
    first: float | None = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        lines = truth.read_text().splitlines()[1:-1] if truth.exists() else []
        for line in lines:
            cells = line.split(",")
            if int(cells[21]) == OFFBOARD:  # custom_mode
                first = float(cells[0]) if first is None else first
                if float(lines[-1].split(",")[0]) - first >= after_s:
                    return
                break
        time.sleep(0.1)
    raise TimeoutError("the tool never got OFFBOARD")


def test_measured_lags_match_the_sitl_and_the_vehicle_is_handed_back(tmp_path: Path) -> None:
    true_tilt, true_thrust, true_t2 = true_responses(math.radians(TILT_DEG))
    # The SITL's model: the attitude loop's mean delay 0.105 s (10-90 % rise 0.14 s); the
    # thrust reaches the motors in the same physics step, then their 0.02 s time constant.
    assert true_tilt == pytest.approx(0.105, abs=0.003)
    assert true_thrust == pytest.approx(0.020, abs=0.002)
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), *NOISE, scenario="ground",
                      speed=SPEED) as sitl:  # fmt: skip
        proc = calibrate(PROFILE, sitl.instance, tmp_path / "log", "--thrust-doublets", "6")
        code, doc, err = finish(proc, 180)
    assert code == 0, err
    assert doc["ok"] and doc["handed_back"] is True
    used = [s for s in doc["steps"] if s["used"]]
    assert sum(s["axis"] in ("roll", "pitch") for s in used) >= 12  # of 16
    assert sum(s["axis"] == "thrust" for s in used) >= 12  # of 18
    # Tolerances. What separates the tool's figure from the model's: its send times are the
    # companion's estimate of the autopilot clock (at 2x, loopback latency and the SITL's
    # pacing jitter: a few ms of simulated time, more when the machine stalls the SITL); the
    # 50 Hz telemetry with 0.002 rad of noise (one step's area: 5 ms standard deviation, the
    # median of 16: under 2 ms). 10 ms is 10 % of the tilt's mean delay. The thrust's figure
    # is the steps fitted together: with 0.01 m/s of velocity noise one step's is good to
    # 11 ms (standard deviation, tests/tools/test_lagfit.py). Measured here (SITL at 2x): the
    # default six steps were -2.6 ms off on average with a 2.9 ms standard deviation (20 runs;
    # one CI run failed at -8.7 ms), these 18 -1.9 ms and 1.8 ms (12 runs): 8 ms is 3.4 of them.
    assert doc["attitude_mean_delay_s"] == pytest.approx(true_tilt, abs=0.010)
    # T2 (the servo's attitude_lag_t2_s2 before the pure delay is taken out): the median of
    # the tilt steps' second moments, good to 1e-3 s^2 with this noise (tests/tools), plus the
    # mean delay's error doubled (T2 = T1^2 - M2); the model's is 0.0043-0.0049 s^2 (3-5 deg).
    assert doc["attitude_t2_s2"] == pytest.approx(true_t2, abs=2.5e-3)
    assert 0.003 < true_t2 < 0.006  # of second order: a first-order lag would have 0
    assert doc["thrust_mean_delay_s"] == pytest.approx(true_thrust, abs=0.008)
    # The pure delay is the link and the SITL's physics step: under 20 ms at 2x.
    assert 0.0 <= doc["actuation_delay_s"] < 0.02
    assert doc["attitude_lag_s"] + doc["actuation_delay_s"] == pytest.approx(
        doc["attitude_mean_delay_s"], abs=2e-5
    )
    assert doc["thrust_lag_s"] + doc["actuation_delay_s"] == pytest.approx(
        doc["thrust_mean_delay_s"], abs=2e-5
    )
    assert 0.0 < doc["fit_rms_rad"] < 0.004  # the noise (0.002 rad) and a FOPDT's misfit
    # Handed back: hovering in AUTO_LOITER, armed and in the air, not in OFFBOARD.
    t = truth_rows(truth)
    assert t["armed"][0] == 0 and -t["z"].min() > 2.5  # it took off (to 3 m)
    assert (t["custom_mode"] == OFFBOARD).any()
    assert t["custom_mode"][-1] == LOITER and t["armed"][-1] == 1
    assert t["landed_state"][-1] == 2  # MAV_LANDED_STATE_IN_AIR
    offboard = t["custom_mode"] == OFFBOARD
    tilt = np.maximum(np.abs(t["roll"][offboard]), np.abs(t["pitch"][offboard]))
    # The steps and the recentring (the autopilot's velocity loop at 0.8 m/s) stay small.
    assert math.degrees(tilt.max()) < TILT_DEG + 5.0
    csv_rows = (tmp_path / "log" / "lag_samples.csv").read_text().splitlines()
    assert len(csv_rows) > 1000 and (tmp_path / "log" / "calibrate_lag.json").is_file()


def test_a_landed_vehicle_is_not_armed_without_permission(tmp_path: Path) -> None:
    profile = derived_profile(tmp_path, {"supervisor.auto": False})
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), scenario="ground",
                      speed=SPEED) as sitl:  # fmt: skip
        code, doc, err = finish(calibrate(profile, sitl.instance, tmp_path / "log"), 60)
        time.sleep(1.0)
    assert code == 1
    assert "supervisor.auto is false" in err and not doc["ok"]
    assert not truth_rows(truth)["armed"].any()


def test_a_gcs_leaving_offboard_stops_the_calibration_at_once(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), *NOISE, scenario="paper",
                      speed=SPEED) as sitl:  # fmt: skip
        proc = calibrate(PROFILE, sitl.instance, tmp_path / "log")
        try:
            wait_for_offboard(truth, proc, after_s=3.0)
            gcs = gcs_connection(sitl.instance)
            gcs.mav.command_long_send(sitl.system_id, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)  # POSCTL
            code, doc, err = finish(proc, 60)
            gcs.close()
            time.sleep(2.0)  # the truth log flushes every simulated second
        finally:
            proc.kill()
    assert code == 1 and not doc["ok"]
    assert "left OFFBOARD" in err and doc["handed_back"] is None
    t = truth_rows(truth)
    # Control stayed with the GCS: nothing switched the vehicle back.
    assert t["custom_mode"][-1] == POSCTL
    # Nothing was sent after the tool heard of the switch (its own .tlog, in order) but what
    # the 20 Hz stream may have re-sent before the next 20 ms tick's check stopped it.
    mlog = mavutil.mavlink_connection(str(tmp_path / "log" / "companion.tlog"), dialect="common")
    after, seen = 0, False
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.custom_mode == POSCTL:
            seen = True
        elif seen and kind in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
            after += 1
    assert seen and after <= 2


def test_sigint_hands_the_vehicle_back(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), scenario="paper",
                      speed=SPEED) as sitl:  # fmt: skip
        proc = calibrate(PROFILE, sitl.instance, tmp_path / "log")
        try:
            wait_for_offboard(truth, proc, after_s=2.0)
            proc.send_signal(signal.SIGINT)
            code, doc, err = finish(proc, 60)
            time.sleep(2.0)
        finally:
            proc.kill()
    assert code == 1 and "interrupted" in err
    assert doc["handed_back"] is True
    t = truth_rows(truth)
    assert t["custom_mode"][-1] == LOITER and t["armed"][-1] == 1


def test_bad_options_exit_2_before_connecting(tmp_path: Path) -> None:
    bad = (
        ("--tilt-deg", "12"),
        ("--steps", "0"),
        ("--tilt-deg", "nan"),
        ("--thrust-doublets", "0"),
    )
    for extra in bad:
        proc = calibrate(PROFILE, 0, tmp_path / "log", *extra)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 2, extra
        assert extra[0] in err  # the message names the option
    assert not (tmp_path / "log").exists()  # nothing connected, nothing written
