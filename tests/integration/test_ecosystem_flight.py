"""Whole flights of the real companion process against the real SITL process (issue 6).

- A signed flight: SITL ``--signing-key`` and the profile's ``link.signing_key_file`` hold the
  same key; the paper scenario converges on the pymavlink backend and everything the companion
  sent was signed.
- A companion holding the wrong key never gets the vehicle to move: it hears no valid
  HEARTBEAT (the SITL's are signed with the other key), exits 1 saying so, the SITL drops what
  it sent as badly signed, and the truth log shows the vehicle still disarmed on the ground.
- A companion on the mavsdk backend refuses an ArduPilot vehicle at connect (exit 2 as for a
  bad profile, both keys named), and the vehicle is never armed.
- The daemon started on the ground against the ArduPilot personality (``supervisor.auto``):
  arms, takes off, servos and converges.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from flightcheck import assert_converged_safely
from flightlib import derived_profile, fly, transition_time
from pymavlink import mavutil

from sitl.truthlog import read_truth_log

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SPEED = 2.0
OWN_COMPONENT = 191  # the profile's link.own_component
MAVLINK2_SIGNED = 0x01  # incompat_flags bit of a signed MAVLink 2 frame


def key_file(tmp_path: Path, name: str, passphrase: str) -> Path:
    path = tmp_path / name
    path.write_text(passphrase + "\n")
    return path


def outgoing_frames(tlog: Path) -> list[bytes]:
    """The raw frames the companion sent (source component 191), from its .tlog."""
    mlog = mavutil.mavlink_connection(str(tlog))
    frames = []
    while (msg := mlog.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA" and msg.get_srcComponent() == OWN_COMPONENT:
            frames.append(bytes(msg.get_msgbuf()))
    return frames


def test_signed_paper_flight_converges(tmp_path: Path):
    key = key_file(tmp_path, "signing.key", "ibvs ecosystem passphrase")
    profile = derived_profile(tmp_path, {"link.signing_key_file": str(key)})
    res = fly(
        tmp_path / "flight",
        profile=profile,
        speed=SPEED,
        timeout_s=120,
        sitl_args=("--signing-key", str(key)),
    )
    assert res.companion_exit == 0, res.companion
    assert_converged_safely(res, in_view=True)
    assert res.sitl is not None
    # The SITL checked every datagram of the companion and found none badly signed.
    assert res.sitl["api"]["messages"] > 100
    assert res.sitl["api"]["bad_signature"] == 0, res.sitl["api"]
    frames = outgoing_frames(tmp_path / "flight" / "companion.tlog")
    assert len(frames) > 100
    assert all(f[0] == 0xFD and f[2] & MAVLINK2_SIGNED for f in frames)


def test_a_companion_with_the_wrong_key_cannot_move_the_vehicle(tmp_path: Path):
    right = key_file(tmp_path, "right.key", "the vehicle's passphrase")
    wrong = key_file(tmp_path, "wrong.key", "somebody else's passphrase")
    # From the ground with supervisor.auto: with the right key this companion would arm and
    # take off (test_daemon_from_the_ground_against_arducopter shows it does).
    profile = derived_profile(
        tmp_path,
        {
            "link.signing_key_file": str(wrong),
            # The companion sends first (its HEARTBEATs) to the SITL's API port, so the SITL's
            # signature check is exercised too; under udpin it would wait for a valid peer.
            "link.url": "udpout://127.0.0.1:14580",
            "link.connect_timeout_s": 4.0,
            "supervisor.auto": True,
        },
    )
    res = fly(
        tmp_path / "flight",
        scenario="ground",
        profile=profile,
        speed=SPEED,
        timeout_s=60,
        sitl_args=("--signing-key", str(right)),
    )
    assert not res.hung, res.notes
    assert res.companion_exit == 1
    out = "\n".join((tmp_path / "flight" / "companion.out").read_text().splitlines())
    assert "no HEARTBEAT" in out, out[-2000:]
    assert transition_time(res.companion, "arming") is None
    assert res.sitl is not None
    api = res.sitl["api"]
    assert api["bad_signature"] >= 2, api  # it heard the companion, and refused every message
    truth = {k: np.asarray(v) for k, v in read_truth_log(tmp_path / "flight" / "truth.csv").items()}
    assert truth["t"][-1] > 4.0  # the SITL ran for the whole connect timeout and more
    assert not truth["armed"].any()
    moved = np.hypot(np.hypot(truth["x"] - truth["x"][0], truth["y"] - truth["y"][0]), truth["z"])
    assert moved.max() < 0.01
    assert max(np.abs(truth[c]).max() for c in ("vx", "vy", "vz")) < 0.01


def fly_from_the_ground_against_arducopter(
    tmp_path: Path, overrides: dict[str, Any], timeout_s: float
) -> Any:
    """The companion with the profile ``overrides`` against a landed ArduPilot personality."""
    return fly(
        tmp_path / "flight",
        scenario="ground",
        profile=derived_profile(tmp_path, overrides),
        speed=SPEED,
        timeout_s=timeout_s,
        sitl_args=("--autopilot", "ardupilot"),
    )


def test_daemon_from_the_ground_against_arducopter(tmp_path: Path):
    res = fly_from_the_ground_against_arducopter(
        tmp_path,
        {"link.autopilot": "auto", "supervisor.auto": True, "control.output.mode": "attitude"},
        timeout_s=150,
    )
    assert res.companion_exit == 0, res.companion
    order = [transition_time(res.companion, s) for s in ("arming", "taking_off", "servoing")]
    assert all(t is not None for t in order), res.companion
    assert order == sorted(order)
    truth = {k: np.asarray(v) for k, v in read_truth_log(tmp_path / "flight" / "truth.csv").items()}
    assert truth["armed"][0] == 0 and truth["armed"].any()
    assert -truth["z"].min() > 2.0  # it climbed towards the 3 m takeoff altitude
    assert_converged_safely(res, in_view=True)


def test_mavsdk_companion_refuses_an_ardupilot_vehicle_at_connect(tmp_path: Path):
    """``link.autopilot: auto`` cannot be refused when the profile loads: the HEARTBEAT ends
    the connect with an error naming both keys, and the vehicle is never armed."""
    res = fly_from_the_ground_against_arducopter(
        tmp_path,
        {"link.backend": "mavsdk", "link.autopilot": "auto", "supervisor.auto": True},
        timeout_s=60,
    )
    assert not res.hung, res.notes
    assert res.companion_exit == 2  # the profile does not fit the vehicle found
    out = (tmp_path / "flight" / "companion.out").read_text()
    assert "link.backend" in out and "link.autopilot" in out and "pymavlink" in out, out[-2000:]
    assert transition_time(res.companion, "arming") is None
    truth = read_truth_log(tmp_path / "flight" / "truth.csv")
    assert not any(truth["armed"]) and max(abs(z) for z in truth["z"]) < 0.01
