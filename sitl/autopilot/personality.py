"""Which autopilot the SITL impersonates: its engine class and its parameter table."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from sitl.autopilot.ardupilot import ALL_PARAMS, ArduCopterAutopilot, validate_arducopter_param
from sitl.autopilot.autopilot import Autopilot
from sitl.autopilot.params import DEFAULT_PARAMS, validate_param

AUTOPILOTS = ("px4", "ardupilot")


@dataclass(frozen=True)
class Personality:
    """``autopilot``: the class flying the vehicle; ``params``: name -> (default, MAVLink type)
    served over the PARAM protocol; ``validate(name, value)``: why a value is refused, or None;
    ``bytewise``: integer parameters travel byte-wise in PARAM_VALUE (PX4) or as floats."""

    name: str
    autopilot: type[Autopilot]
    params: dict[str, tuple[float, str]]
    validate: Callable[[str, float], str | None]
    bytewise: bool = True


def personality(name: str) -> Personality:
    """The personality for ``--autopilot NAME`` (``px4`` or ``ardupilot``); KeyError if unknown."""
    if name == "px4":
        return Personality("px4", Autopilot, DEFAULT_PARAMS, validate_param)
    if name == "ardupilot":
        return Personality(
            "ardupilot", ArduCopterAutopilot, ALL_PARAMS, validate_arducopter_param, False
        )
    raise KeyError(f"unknown autopilot '{name}' (have: {', '.join(AUTOPILOTS)})")
