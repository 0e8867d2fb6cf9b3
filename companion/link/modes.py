"""Flight modes behind an autopilot-neutral name, and each autopilot's encoding of them.

The link speaks :class:`FlightMode`; a personality (:class:`Px4Modes`, :class:`ArduCopterModes`)
turns it into the HEARTBEAT ``custom_mode`` it will show and the MAV_CMD_DO_SET_MODE parameters
that request it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink


class FlightMode(enum.Enum):
    """What the companion needs to tell apart, whatever the autopilot calls it."""

    OFFBOARD = "offboard"  # follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED)
    POSITION = "position"  # pilot position control (PX4 POSCTL)
    TAKEOFF = "takeoff"
    HOLD = "hold"  # hover in place (PX4 AUTO.LOITER)
    LAND = "land"
    RTL = "rtl"
    MANUAL = "manual"
    OTHER = "other"  # known to the autopilot, of no use to the companion
    UNKNOWN = "unknown"  # no HEARTBEAT yet


class AutopilotModes(Protocol):
    """An autopilot's mode encoding."""

    name: str

    def decode(self, custom_mode: int) -> FlightMode:
        """The mode a HEARTBEAT's ``custom_mode`` means."""
        ...

    def label(self, custom_mode: int) -> str:
        """The autopilot's own name for ``custom_mode`` (for logs)."""
        ...

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE requesting ``mode``; KeyError if it has none."""
        ...


PX4_MAIN_NAMES = {
    1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
    7: "STABILIZED", 8: "RATTITUDE",
}  # fmt: skip
PX4_AUTO_SUB_NAMES = {
    1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
    8: "FOLLOW_TARGET", 9: "PRECLAND",
}  # fmt: skip


def px4_custom_mode(main: int, sub: int) -> int:
    """PX4's HEARTBEAT custom_mode: main << 16 | sub << 24."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class Px4Modes:
    """PX4: FlightMode <-> (main, sub) of ``custom_mode``."""

    name: str = "px4"
    modes: dict[FlightMode, tuple[int, int]] = field(
        default_factory=lambda: {
            FlightMode.OFFBOARD: (6, 0),
            FlightMode.POSITION: (3, 0),
            FlightMode.TAKEOFF: (4, 2),
            FlightMode.HOLD: (4, 3),
            FlightMode.LAND: (4, 6),
            FlightMode.RTL: (4, 5),
            FlightMode.MANUAL: (1, 0),
        }
    )

    def decode(self, custom_mode: int) -> FlightMode:
        main, sub = px4_main_sub(custom_mode)
        for mode, (m, s) in self.modes.items():
            # Only AUTO distinguishes its sub modes; POSCTL's sub (orbit, ...) is still POSCTL.
            if m == main and (s == sub or m != 4):
                return mode
        return FlightMode.OTHER

    def label(self, custom_mode: int) -> str:
        main, sub = px4_main_sub(custom_mode)
        name = PX4_MAIN_NAMES.get(main, f"MAIN{main}")
        if main == 4:
            return f"{name}.{PX4_AUTO_SUB_NAMES.get(sub, f'SUB{sub}')}"
        return name

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        main, sub = self.modes[mode]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def custom_mode(self, mode: FlightMode) -> int:
        return px4_custom_mode(*self.modes[mode])


ARDUCOPTER_LOITER = 5
ARDUCOPTER_BRAKE = 17
# ``link.arducopter_hold`` -> the mode number FlightMode.HOLD asks ArduCopter for.
ARDUCOPTER_HOLD_MODES = {"brake": ARDUCOPTER_BRAKE, "loiter": ARDUCOPTER_LOITER}


@dataclass(frozen=True)
class ArduCopterModes:
    """ArduCopter: FlightMode <-> ``custom_mode`` number (GUIDED takes our setpoints).

    FlightMode.OFFBOARD is GUIDED (4) for velocity setpoints and GUIDED_NOGPS (20) for
    attitude setpoints (:meth:`offboard_params`); both decode as OFFBOARD, so the supervisor's
    "left OFFBOARD" check holds for either. Takeoff in GUIDED and the thrust semantics are the
    link's job (:mod:`companion.link.mavlink_link`).

    FlightMode.HOLD (after takeoff, at a hand-back) asks for ``hold_mode``: BRAKE (17) by
    default, which holds position and altitude and ignores the RC sticks; LOITER (5) flies the
    throttle stick as a climb rate, so with nobody on the sticks and the throttle low it
    descends until it lands. Both decode as HOLD.
    """

    name: str = "arducopter"
    hold_mode: int = ARDUCOPTER_BRAKE
    modes: dict[FlightMode, int] = field(
        default_factory=lambda: {
            FlightMode.OFFBOARD: 4,  # GUIDED
            FlightMode.POSITION: 16,  # POSHOLD
            FlightMode.HOLD: ARDUCOPTER_LOITER,  # decoding; requests use hold_mode
            FlightMode.LAND: 9,
            FlightMode.RTL: 6,
            FlightMode.MANUAL: 0,  # STABILIZE
        }
    )
    names: dict[int, str] = field(
        default_factory=lambda: {
            0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
            9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS",
        }
    )  # fmt: skip

    def __post_init__(self) -> None:
        if self.hold_mode not in ARDUCOPTER_HOLD_MODES.values():
            raise ValueError(f"ArduCopter hold mode must be BRAKE or LOITER, got {self.hold_mode}")

    def decode(self, custom_mode: int) -> FlightMode:
        if custom_mode == 20:  # GUIDED_NOGPS also follows SET_ATTITUDE_TARGET
            return FlightMode.OFFBOARD
        if custom_mode in (ARDUCOPTER_BRAKE, ARDUCOPTER_LOITER):
            return FlightMode.HOLD
        for mode, number in self.modes.items():
            if number == custom_mode:
                return mode
        return FlightMode.OTHER

    def label(self, custom_mode: int) -> str:
        return self.names.get(custom_mode, f"MODE{custom_mode}")

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        number = self.hold_mode if mode is FlightMode.HOLD else self.modes[mode]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0

    def offboard_params(self, attitude: bool) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 for following our setpoints: GUIDED_NOGPS for attitude
        setpoints (SET_ATTITUDE_TARGET), GUIDED for velocity ones."""
        number = ARDUCOPTER_GUIDED_NOGPS if attitude else self.modes[FlightMode.OFFBOARD]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0


ARDUCOPTER_GUIDED_NOGPS = 20


class AutoModes:
    """The personality the HEARTBEAT's ``autopilot`` field names (``link.autopilot: auto``).

    PX4's until :meth:`select` sees MAV_AUTOPILOT_ARDUPILOTMEGA (3); the link calls it on every
    HEARTBEAT of its autopilot, before the mode is decoded. ``arducopter_hold``: the hold mode
    number the ArduCopter personality asks for (:class:`ArduCopterModes`).
    """

    def __init__(self, arducopter_hold: int = ARDUCOPTER_BRAKE) -> None:
        self.arducopter_hold = arducopter_hold
        self.inner: Px4Modes | ArduCopterModes = Px4Modes()

    @property
    def name(self) -> str:
        return self.inner.name

    def select(self, autopilot_type: int) -> None:
        """Switch to the personality of HEARTBEAT.autopilot (MAV_AUTOPILOT)."""
        if autopilot_type == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            if not isinstance(self.inner, ArduCopterModes):
                self.inner = ArduCopterModes(hold_mode=self.arducopter_hold)
        elif autopilot_type == mavlink.MAV_AUTOPILOT_PX4 and not isinstance(self.inner, Px4Modes):
            self.inner = Px4Modes()

    def decode(self, custom_mode: int) -> FlightMode:
        return self.inner.decode(custom_mode)

    def label(self, custom_mode: int) -> str:
        return self.inner.label(custom_mode)

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        return self.inner.set_mode_params(mode)


def arducopter(modes: AutopilotModes) -> ArduCopterModes | None:
    """The ArduCopter personality behind ``modes`` (itself or the one AutoModes selected)."""
    inner = modes.inner if isinstance(modes, AutoModes) else modes
    return inner if isinstance(inner, ArduCopterModes) else None


def modes_for(autopilot: str, arducopter_hold: str = "brake") -> AutopilotModes:
    """The mode personality named in the profile (``link.autopilot``; ``auto``: from the
    HEARTBEAT, see :class:`AutoModes`); ``arducopter_hold`` (``brake`` or ``loiter``,
    ``link.arducopter_hold``) is the mode ArduCopter holds in."""
    hold = ARDUCOPTER_HOLD_MODES[arducopter_hold]
    if autopilot == "auto":
        return AutoModes(hold)
    if autopilot == "px4":
        return Px4Modes()
    if autopilot == "arducopter":
        return ArduCopterModes(hold_mode=hold)
    raise KeyError(f"no mode personality for autopilot '{autopilot}'")
