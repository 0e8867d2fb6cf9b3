"""Which messages of a link are the truth, how they are stamped, and what must be asked for.

- ``px4_sih``: HIL_STATE_QUATERNION, stamped by its own ``time_usec`` (PX4's boot time) where
  it carries one. PX4 (v1.14-1.16) sends it with ``time_usec`` 0: then, as SIM_STATE below,
  by the newest clock on the same link, there HIL_ACTUATOR_CONTROLS' ``time_usec`` (its boot
  time, about 125 Hz, sent from the same loop). PX4 SIH streams both unasked on its display
  link, so nothing is requested.
- ``sim_state``: SIM_STATE, which has no time field. Each one is stamped with the
  ``time_boot_ms`` (or boot ``time_usec``) of the newest message that carries one (ATTITUDE,
  SYSTEM_TIME, ...) from the
  same system and component on the same link. Why: an autopilot sends its streams from its
  main loop in order, so that message left in the same loop iteration as the SIM_STATE or in
  an earlier one; the stamp is exact when both go out in one iteration with the clock first,
  and otherwise early by at most one period of the clock message. A mapping through the local
  clock instead would add the network's jitter and, against a SITL running faster than real
  time, need the clock rate estimated as well. ATTITUDE is requested at the SIM_STATE's rate,
  in the same datagram, so both streams start in one loop iteration with the same phase.
  ArduPilot streams neither until asked, so the requests (SET_MESSAGE_INTERVAL) are repeated
  every ``REQUEST_PERIOD_S`` until the autopilot has answered every one (COMMAND_ACK), and
  again whenever the truth or its clock stops arriving (an autopilot restart).

:class:`VehicleStatus` keeps armed / custom_mode (HEARTBEAT) and landed_state
(EXTENDED_SYS_STATE) for the truth log's mode columns; -1 until heard.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink

from sitl.follow.truth import GeoTruth, from_hil_state_quaternion, from_sim_state, sim_state_latlon

log = logging.getLogger("sitl.camera")

SourceName = Literal["px4_sih", "sim_state"]
SOURCES: tuple[str, ...] = ("px4_sih", "sim_state")
# A time_usec beyond this (us, about 11.6 days) is Unix time, not time since boot.
BOOT_USEC_MAX = 1e12
REQUEST_PERIOD_S = 1.0  # local (wall) s between repeated requests
FRESH_S = 1.0  # a stream heard within this many local s is flowing
STATUS_RATE_HZ = 2.0  # EXTENDED_SYS_STATE, asked for with the SIM_STATE
# HEARTBEATs of these types are not the vehicle's autopilot.
NOT_AUTOPILOT_TYPES = {
    mavlink.MAV_TYPE_GCS,
    mavlink.MAV_TYPE_CAMERA,
    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink.MAV_TYPE_GIMBAL,
    mavlink.MAV_TYPE_ADSB,
}


def _boot_time_s(msg: Any) -> float | None:
    """The autopilot's boot time (s) a message carries: ``time_boot_ms``, or a ``time_usec``
    that is time since boot (not Unix time); None without one."""
    t_ms = getattr(msg, "time_boot_ms", None)
    if t_ms is not None:
        return t_ms * 1e-3
    t_us = getattr(msg, "time_usec", None)
    if t_us is not None and 0 < t_us < BOOT_USEC_MAX:
        return t_us * 1e-6
    return None


def is_autopilot_heartbeat(msg: Any) -> bool:
    return (
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        and msg.type not in NOT_AUTOPILOT_TYPES
    )


@dataclass
class VehicleStatus:
    """What the truth log's mode columns say: -1 until heard."""

    armed: int = -1
    custom_mode: int = -1
    landed_state: int = -1


class StatusTracker:
    """armed/custom_mode and landed_state per system, from any link that carries them."""

    def __init__(self) -> None:
        self._by_system: dict[int, VehicleStatus] = {}

    def feed(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and is_autopilot_heartbeat(msg):
            st = self._by_system.setdefault(msg.get_srcSystem(), VehicleStatus())
            st.armed = int(bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
            st.custom_mode = int(msg.custom_mode)
        elif kind == "EXTENDED_SYS_STATE":
            st = self._by_system.setdefault(msg.get_srcSystem(), VehicleStatus())
            st.landed_state = int(msg.landed_state)

    def status(self, system_id: int | None) -> VehicleStatus:
        """The status of ``system_id``; all -1 when nothing was heard from it."""
        if system_id is None:
            return VehicleStatus()
        return self._by_system.get(system_id, VehicleStatus())


class TruthSource:
    """Picks the truth out of one link's messages, for one vehicle (the first heard).

    ``feed(msg, now)`` returns a :class:`GeoTruth` for a truth message of the followed vehicle;
    ``requests(mav, now)`` packs what must be asked for now (the caller flushes the link).
    ``now``: local monotonic time (s).
    """

    def __init__(self, name: SourceName, rate_hz: float, own_system: int) -> None:
        self.name = name
        self.own_system = own_system  # ours, to pick the answers to our requests
        self.rate_hz = rate_hz
        self.truth_type = "HIL_STATE_QUATERNION" if name == "px4_sih" else "SIM_STATE"
        self.system_id: int | None = None
        self.component_id: int | None = None
        self.other_vehicles = 0  # truth messages of another system or component, ignored
        self.unstamped = 0  # truth without a time of its own before any clock: dropped
        self.latlon_kind: str | None = None
        self.requests_sent = 0
        self._clock_s: float | None = None
        self._clock_rx: float | None = None
        self._truth_rx: float | None = None
        self._next_request = 0.0
        self._autopilot: tuple[int, int] | None = None  # (system, component) of a HEARTBEAT
        self._acks = 0  # SET_MESSAGE_INTERVAL answers since the last batch of requests
        self._answered = False
        self._refusals_logged: set[int] = set()

    def feed(self, msg: Any, now: float) -> GeoTruth | None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._autopilot is None and kind == "HEARTBEAT" and is_autopilot_heartbeat(msg):
            self._autopilot = src
        if kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if getattr(msg, "target_system", 0) not in (0, self.own_system):
                return None  # answering someone else on the link
            self._acks += 1
            self._answered = self._acks >= len(self._wanted())
            if (
                msg.result != mavlink.MAV_RESULT_ACCEPTED
                and msg.result not in self._refusals_logged
            ):
                self._refusals_logged.add(msg.result)
                log.warning(
                    "the autopilot answered SET_MESSAGE_INTERVAL with result %d", msg.result
                )
            return None
        if kind == self.truth_type:
            if self.system_id is None:
                self.system_id, self.component_id = src
                log.info("following %s of system %d component %d", kind, *src)
            elif src != (self.system_id, self.component_id):
                self.other_vehicles += 1
                return None
            self._truth_rx = now
            if kind == "HIL_STATE_QUATERNION" and msg.time_usec > 0:
                return from_hil_state_quaternion(msg)
            if self._clock_s is None:
                self.unstamped += 1
                return None
            if kind == "HIL_STATE_QUATERNION":
                return from_hil_state_quaternion(msg, self._clock_s)
            _, _, latlon_kind = sim_state_latlon(msg)
            if latlon_kind != self.latlon_kind:
                self.latlon_kind = latlon_kind
                if latlon_kind != "int":
                    log.warning(
                        "SIM_STATE has no lat_int/lon_int: position from its float lat/lon (%s),"
                        " float32: steps of ~0.4 m",
                        "degE7" if latlon_kind == "float_degE7" else "degrees",
                    )
            return from_sim_state(msg, self._clock_s)
        t_s = _boot_time_s(msg)
        if t_s is not None:
            wanted = (self.system_id, self.component_id) if self.system_id is not None else None
            # The newest time: a message built earlier but sent later must not move it back;
            # a jump back of more than a second is a restarted autopilot.
            newer = self._clock_s is None or t_s >= self._clock_s or t_s < self._clock_s - 1.0
            if (wanted is None or src == wanted) and newer:
                self._clock_s = t_s
                self._clock_rx = now
        return None

    def _fresh(self, rx: float | None, now: float) -> bool:
        return rx is not None and now - rx < FRESH_S

    def _wanted(self) -> tuple[tuple[int, float], ...]:
        """(message id, interval us) to ask for: the clock first, at the truth's rate."""
        interval_us = 1e6 / self.rate_hz
        return (
            (mavlink.MAVLINK_MSG_ID_ATTITUDE, interval_us),
            (mavlink.MAVLINK_MSG_ID_SIM_STATE, interval_us),
            (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6 / STATUS_RATE_HZ),
        )

    def requests(self, mav: Any, now: float) -> bool:
        """Pack SET_MESSAGE_INTERVAL requests into ``mav`` when due; True if any were packed."""
        if self.name != "sim_state" or now < self._next_request:
            return False
        flowing = self._fresh(self._truth_rx, now) and self._fresh(self._clock_rx, now)
        if self._answered and flowing:
            return False
        self._next_request = now + REQUEST_PERIOD_S
        self._answered = False
        self._acks = 0
        # Broadcast (0, 0) until the autopilot's HEARTBEAT says who it is: an autopilot that
        # listens (udpout) says nothing before it hears from us.
        target = self._autopilot or (0, 0)
        for msg_id, interval in self._wanted():
            mav.command_long_send(
                *target, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0
            )
        self.requests_sent += 1
        return True
