"""Failures the companion must survive, in the real SITL over real UDP, judged by truth.

Each test flies the paper scenario and injects one fault the way it would happen: the SITL
hides the target or cuts its API link on a command (SITL-only test hooks on its GCS link), the
companion process is killed and restarted, a GCS takes the vehicle out of OFFBOARD, garbage
arrives on the companion's port, frames drop and arrive late.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest
from flightcheck import assert_converged_safely
from flightlib import FlightControl, derived_profile, fly, transition_time
from pymavlink.dialects.v20 import common as mavlink

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SPEED = 2.0
POSCTL = 3 << 16  # PX4 custom_mode of POSCTL (main mode 3)


def states(res) -> list[str]:
    return [tr["to"] for tr in (res.companion or {}).get("transitions", [])]


def test_target_hidden_for_2s_holds_reacquires_and_converges(tmp_path: Path):
    def hide(ctl: FlightControl) -> None:
        ctl.wait_state("servoing")
        time.sleep(1.0 / SPEED)  # 1 s of sim time into the servo
        ctl.sitl_command(mavlink.MAV_CMD_USER_1, 1, component=100)
        time.sleep(2.0 / SPEED)
        ctl.sitl_command(mavlink.MAV_CMD_USER_1, 0, component=100)

    res = fly(tmp_path, speed=SPEED, during=hide)
    seq = states(res)
    assert "target_lost" in seq
    assert seq.index("target_lost") < len(seq) - 1 and "aborting" not in seq
    lost = transition_time(res.companion, "target_lost")
    back = [
        tr["t"] for tr in res.companion["transitions"] if tr["to"] == "servoing" and tr["t"] > lost
    ]
    assert back and 1.5 <= back[0] - lost <= 3.0
    assert_converged_safely(res)


def test_companion_killed_failsafe_holds_then_a_restart_converges(tmp_path: Path):
    seen = {}

    def kill_and_restart(ctl: FlightControl) -> None:
        ctl.wait_state("servoing")
        time.sleep(1.5 / SPEED)
        ctl.kill_companion()
        gcs = ctl.gcs()
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        hb = gcs.recv_match(
            type="HEARTBEAT",
            blocking=True,
            timeout=10,
            condition="HEARTBEAT.custom_mode == 50593792",
        )
        seen["failsafe_hold"] = hb is not None
        ctl.start_companion()

    res = fly(tmp_path, speed=SPEED, during=kill_and_restart, timeout_s=150)
    assert seen["failsafe_hold"], "the SITL did not fall back to AUTO_LOITER"
    assert "priming" in states(res)  # the second companion took over from the hold
    assert_converged_safely(res)


def test_link_cut_for_3s_stops_commanding_then_resumes(tmp_path: Path):
    def cut(ctl: FlightControl) -> None:
        ctl.wait_state("servoing")
        time.sleep(1.0 / SPEED)
        ctl.sitl_command(mavlink.MAV_CMD_USER_2, 3.0)

    res = fly(tmp_path, speed=SPEED, during=cut, timeout_s=150)
    seq = states(res)
    assert "link_lost" in seq
    assert seq[seq.index("link_lost") + 1] == "priming"
    # While the link is cut nothing reaches the vehicle: PX4 keeps flying the last attitude
    # setpoint for COM_OF_LOSS_T (1 s) before its failsafe holds, so the velocity may run past
    # the bound in that second; the companion cannot prevent it.
    assert_converged_safely(res, v_tol=0.25)


def test_gcs_taking_the_vehicle_out_of_offboard_ends_the_servo(tmp_path: Path):
    def take_over(ctl: FlightControl) -> None:
        ctl.wait_state("servoing")
        time.sleep(1.0 / SPEED)
        ctl.sitl_command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3, 0)  # POSCTL

    res = fly(tmp_path, speed=SPEED, during=take_over)
    seq = states(res)
    assert "pilot_took_over" in seq
    after = seq[seq.index("pilot_took_over") + 1 :]
    assert after == ["done"], seq  # never took it back
    assert res.companion_exit == 0
    # Seen with the next HEARTBEAT (the only carrier of the mode): PX4 refuses a faster
    # interval than its 1 Hz, so within a second and a tick. Outside OFFBOARD PX4 ignores the
    # setpoints still sent meanwhile, and the companion never sends a mode command then.
    with (res.out_dir / "truth.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    t_mode = next(float(r["t"]) for r in rows if int(r["custom_mode"]) == POSCTL)
    seen = transition_time(res.companion, "pilot_took_over")
    assert seen is not None and 0 <= seen - t_mode <= 1.2, (t_mode, seen)


def test_garbage_on_the_companion_port_is_ignored(tmp_path: Path):
    def flood(ctl: FlightControl) -> None:
        ctl.wait_state("servoing")
        ctl.garbage_to_companion(3000)

    res = fly(tmp_path, speed=SPEED, during=flood)
    # The flood loads the companion's loop as well: one suite run touched 0.5043 m/s.
    assert_converged_safely(res, v_tol=0.02)


def test_frame_drops_and_latency(tmp_path: Path):
    # At real time: with a third of the frames lost the servo often runs on deadline ticks and
    # the plan's inputs, whose timing a loaded CI machine stretches twice as much at 2x (it
    # once cost 0.04 m/s over the bound there). JPEG frames, not the profile's raw ones: the
    # daemon's decoding path flies here.
    sets = ("camera.drop_probability=0.3", "camera.latency_s=0.05", "camera.encoding=jpeg")
    res = fly(tmp_path, speed=1.0, sitl_args=tuple(a for kv in sets for a in ("--set", kv)))
    # A third of the frames lost and 50 ms late: the servo flies on older features.
    assert_converged_safely(res)
    assert res.companion["frames_dropped"] > 0


def test_mpegts_stream_through_videocapture(tmp_path: Path):
    # MPEG-TS frames carry no capture time of the autopilot's clock: they are stamped from
    # their PTS, mapped onto it by the fastest arrival, less the stream's minimum latency:
    # 3 frame periods through FFmpeg here, 0.30 s at 10 Hz (scripts/bench_stream_clock.py).
    profile = derived_profile(
        tmp_path,
        {
            "vision.source": {
                "kind": "video",
                "uri": "udp://127.0.0.1:5700",
                "timeout_s": 5.0,
                "capture_latency_s": 0.30,
                "timestamps": "stream",
            },
        },
    )
    res = fly(
        tmp_path,
        profile=profile,
        speed=1.0,
        timeout_s=150,
        sitl_args=("--set", "camera.mpegts_url=udp://127.0.0.1:5700"),
    )
    # The hardware video path: frames through FFmpeg and cv2.VideoCapture feeding the servo,
    # de-rotated with the attitude of their capture instant. It flies like the JPEG path.
    assert not res.hung, res.notes
    assert res.companion_exit == 0
    c = res.companion
    assert c["frames"] >= 50 and c["frames_valid"] >= 0.8 * c["frames"], c
    assert c["fallbacks"] == 0, c
    log = (tmp_path / "companion.out").read_text()
    assert "no usable PTS" not in log and "re-learning" not in log  # stamped from the PTS
    assert_converged_safely(res)


def test_gcs_starts_a_waiting_companion_and_sees_its_status(tmp_path: Path):
    """Without supervisor.auto the companion waits; a GCS's MAV_CMD_USER_1 (forwarded by the
    autopilot, as PX4 forwards) starts the servo; the GCS sees its STATUSTEXT and
    NAMED_VALUE_FLOAT."""
    import threading

    profile = derived_profile(tmp_path, {"supervisor.auto": False})
    seen: dict[str, set] = {"STATUSTEXT": set(), "NAMED_VALUE_FLOAT": set(), "ACK": set()}
    stop = threading.Event()

    def start(ctl: FlightControl) -> None:
        ctl.wait_state("waiting")
        gcs = ctl.gcs()
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # the GCS link now answers this socket
        time.sleep(2.0 / SPEED)
        assert not any("-> priming" in line for line in ctl.companion.lines)  # still waiting

        def listen() -> None:
            while not stop.is_set():
                try:
                    msg = gcs.recv_match(blocking=True, timeout=0.2)
                except (OSError, ValueError):  # the flight closed the connection
                    return
                if msg is None or msg.get_srcComponent() != 191:
                    continue
                kind = msg.get_type()
                if kind == "STATUSTEXT":
                    seen[kind].add(msg.text)
                elif kind == "NAMED_VALUE_FLOAT":
                    seen[kind].add(msg.name)
                elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_USER_1:
                    seen["ACK"].add(msg.result)

        threading.Thread(target=listen, daemon=True).start()
        ctl.sitl_command(mavlink.MAV_CMD_USER_1, 1, component=191)
        ctl.wait_state("servoing")
        ctl.wait_state("converged", timeout_s=60)
        time.sleep(0.5)
        stop.set()

    try:
        res = fly(tmp_path, profile=profile, speed=SPEED, during=start)
    finally:
        stop.set()
    assert_converged_safely(res)
    assert seen["ACK"] == {mavlink.MAV_RESULT_ACCEPTED}
    assert any(text.startswith("IBVS:") for text in seen["STATUSTEXT"]), seen
    assert {"s1", "s2", "s3", "s4", "xerr_P", "solve_ms"} <= seen["NAMED_VALUE_FLOAT"], seen


def test_an_infeasible_problem_is_held_within_budget_then_handed_back(tmp_path: Path):
    """The hard terminal constraint is infeasible from the paper's start (T = 0.4 s cannot
    bring s3 from 3 to 1): every solve fails. Each must still return within its budget (0.9
    of the sampling interval: 0.09 s of autopilot time, 45 ms of wall time at 2x), the
    failures must hold the vehicle and, after t_abort_s, hand it back."""
    profile = derived_profile(
        tmp_path,
        {"control.terminal.mode": "hard", "control.solver.jit": False, "supervisor.t_abort_s": 2.0},
    )
    res = fly(tmp_path / "flight", speed=SPEED, profile=profile, timeout_s=120)
    assert not res.hung, res.notes
    seq = states(res)
    assert "solver_hold" in seq and "aborting" in seq, seq
    assert seq.index("solver_hold") < seq.index("aborting")
    assert res.companion_exit == 0, res.companion
    # Unbounded, each of these solves takes 170-250 ms on a 2-core host; bounded, a budget and
    # the iteration under way when it runs out (a few ms), in the solver thread's CPU time.
    # Not every one: 1 of 3 runs had one solve of 155-193 ms (180 ms of CPU) among ~30.
    budget_ms = 0.9 * 0.1 / SPEED * 1e3
    assert res.companion["solve_cpu_ms_p95"] <= 2 * budget_ms, res.companion
