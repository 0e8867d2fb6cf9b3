"""PX4 flight modes and their MAVLink encoding: custom_mode = main << 16 | sub << 24."""

from __future__ import annotations

from enum import Enum

MAIN_AUTO = 4


class Px4Mode(Enum):
    """(main, sub) of PX4's px4_custom_mode.h."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_MISSION = (4, 4)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return custom_mode(self.main, self.sub)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Px4Mode | None:
        """The mode (main, sub) names; sub is ignored for modes without sub modes (PX4 does
        the same); AUTO with sub 0 is not a mode. None if unknown."""
        for mode in cls:
            if mode.main == main and (main != MAIN_AUTO or mode.sub == sub):
                return mode
        return None


# MAV_LANDED_STATE
LANDED_UNDEFINED = 0
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4


def custom_mode(main: int, sub: int) -> int:
    """HEARTBEAT.custom_mode of PX4 for (main, sub)."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def decode_custom_mode(mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode."""
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
