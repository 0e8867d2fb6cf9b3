"""The SITL's PX4-like embedded autopilot: controllers, modes, arming, offboard, failsafe."""

from sitl.autopilot.autopilot import Autopilot
from sitl.autopilot.modes import Px4Mode, custom_mode, decode_custom_mode
from sitl.autopilot.params import DEFAULT_PARAMS, validate_param

__all__ = [
    "DEFAULT_PARAMS",
    "Autopilot",
    "Px4Mode",
    "custom_mode",
    "decode_custom_mode",
    "validate_param",
]
