"""The SITL's MAVLink endpoint in process, over real UDP: a command whose handler raises is
still answered (MAV_RESULT_FAILED), so a client never waits out its retries for an ACK."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

from flightlib import PROFILE, free_instance
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.config import load_sitl_config
from sitl.mavlink.endpoint import MavlinkEndpoint
from sitl.mavlink.params import ParamServer


class _BrokenAutopilot:
    def command_arm(self, t: float, arm: bool, force: bool) -> int:
        raise RuntimeError("a bug in the autopilot's arming")


def _ack(endpoint: MavlinkEndpoint, client: Any, command: int) -> Any:
    client.mav.command_long_send(endpoint.system_id, 1, command, 0, 1, 0, 0, 0, 0, 0, 0)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        endpoint.poll(0.0)
        msg = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
        if msg is not None and msg.command == command:
            return msg
    raise TimeoutError(f"no COMMAND_ACK for {command}")


def test_a_command_whose_handler_raises_is_answered_failed() -> None:
    cfg = load_sitl_config(PROFILE).mavlink
    n = free_instance()
    world = SimpleNamespace(autopilot=_BrokenAutopilot(), t=0.0)
    endpoint = MavlinkEndpoint(cfg, n, world, ParamServer({}, lambda name, value: None))
    # A client that talks first, from a port of its own: the endpoint answers its sender.
    client = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{cfg.api_local_port + n}", source_system=255
    )
    try:
        ack = _ack(endpoint, client, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == mavlink.MAV_RESULT_FAILED
        assert endpoint.dropped[f"error in command {mavlink.MAV_CMD_COMPONENT_ARM_DISARM}"] == 1
    finally:
        client.close()
        endpoint.close()
