"""The companion over ``link.url: tcp://HOST:PORT`` against the SITL's TCP server.

ArduPilot SITL serves SERIAL0 as MAVLink on TCP 5760 (+10 per instance there; the bundled
SITL adds N for ``--instance N``, as for its UDP ports): ``companion check`` finds link, camera
and target over it, the paper scenario converges over it against the ArduCopter personality,
and MAVSDK's TCP client (``tcpout://``) reaches the PX4 personality the same way.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
from pathlib import Path

import pytest
from flightcheck import assert_converged_safely
from flightlib import derived_profile, fly
from sitl_process import PROFILE, free_instance, running_sitl

from companion.check import main as check_main
from companion.link import FlightMode, VelocitySetpoint, load_link_config, with_instance

pytestmark = pytest.mark.integration
TCP_BASE = 5760  # ArduPilot SITL's SERIAL0


def _tcp_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _instance() -> int:
    """An instance whose UDP ports and TCP_BASE + N are free."""
    for _ in range(50):
        n = free_instance()
        if _tcp_free(TCP_BASE + n):
            return n
    raise RuntimeError("no instance with a free TCP port")


def test_companion_check_over_tcp(tmp_path: Path, capsys) -> None:
    n = _instance()
    profile = derived_profile(tmp_path, {"link.url": f"tcp://127.0.0.1:{TCP_BASE}"})
    with running_sitl(
        "--tcp-port", str(TCP_BASE), scenario="desired", speed=2.0, instance=n
    ) as sitl:
        code = check_main(["--profile", str(profile), "--instance", str(n)])
        report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        summary = sitl.stop()
    assert code == 0, report
    assert report["link"]["url"] == f"tcp://127.0.0.1:{TCP_BASE + n}"
    assert report["link"]["system_id"] == sitl.system_id
    assert report["detection"]["found"]
    assert summary is not None and summary["tcp"]["messages"] > 0
    assert summary["api"]["messages"] == 0  # nothing came over UDP


@pytest.mark.slow
def test_paper_flight_over_tcp_against_arducopter(tmp_path: Path) -> None:
    n = _instance()
    profile = derived_profile(
        tmp_path,
        {
            "link.url": f"tcp://127.0.0.1:{TCP_BASE}",
            "link.autopilot": "auto",
            "control.output.mode": "attitude",
        },
    )
    res = fly(
        tmp_path,
        profile=profile,
        speed=2.0,
        timeout_s=120,
        instance=n,
        sitl_args=("--autopilot", "ardupilot", "--tcp-port", str(TCP_BASE)),
    )
    assert not res.hung, res.notes
    assert res.companion_exit == 0, res.companion
    assert res.sitl is not None and res.sitl["tcp"]["messages"] > 200, res.sitl
    assert res.sitl["api"]["messages"] == 0
    assert res.sitl["dropped"].get("rejected SET_ATTITUDE_TARGET", 0) < 40, res.sitl["dropped"]
    # The transport is what is tested here; the 0.5 m/s bound itself is judged by the UDP flight
    # tests (on a loaded machine a flight of either kind can pass it by a few cm/s).
    assert_converged_safely(res, in_view=True, v_tol=0.1)


def test_mavsdk_over_tcpout_reaches_px4(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk")
    from companion.link.mavsdk_link import MavsdkLink

    n = _instance()
    with running_sitl("--no-camera", "--tcp-port", str(TCP_BASE), speed=5.0, instance=n) as sitl:
        base = dataclasses.replace(load_link_config(PROFILE), url=f"tcp://127.0.0.1:{TCP_BASE}")
        cfg = dataclasses.replace(with_instance(base, n), backend="mavsdk")

        async def scenario() -> tuple[str, float]:
            link = MavsdkLink(cfg)
            try:
                await link.connect()
                await link.wait_healthy(10.0)
                await link.arm()
                await link.takeoff(2.0)
                await link.wait_mode(FlightMode.HOLD, 20.0)
                forward = VelocitySetpoint((0.5, 0.0, 0.0))
                link.set_setpoint(forward)
                await link.start_offboard()
                for _ in range(20):  # renewed, as the daemon does (the backend's watchdog)
                    link.set_setpoint(forward)
                    await link.sleep_autopilot(0.1)
                vx = link.state.velocity_ned[0]
                mode = link.state.mode_label
                link.stop_streaming()
                await link.hold()
                return mode, vx
            finally:
                await link.close()

        mode, vx = asyncio.run(asyncio.wait_for(scenario(), 90.0))
        summary = sitl.stop()
    assert mode == "OFFBOARD" and vx > 0.3
    assert summary is not None and summary["tcp"]["messages"] > 0
    assert summary["api"]["messages"] == 0
