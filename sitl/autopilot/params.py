"""The PX4 parameters this SITL implements: defaults, types and the checks PARAM_SET runs."""

from __future__ import annotations

import math

# name -> (default value, MAVLink parameter type "REAL32" or "INT32")
DEFAULT_PARAMS: dict[str, tuple[float, str]] = {
    "COM_OF_LOSS_T": (1.0, "REAL32"),  # s without offboard setpoint before the failsafe
    "COM_OBL_RC_ACT": (5, "INT32"),  # offboard-loss action: 0 POSCTL, 4 LAND, 5 HOLD
    "MIS_TAKEOFF_ALT": (2.5, "REAL32"),  # m above home
    "MPC_XY_VEL_MAX": (12.0, "REAL32"),  # m/s
    "MPC_Z_VEL_MAX_UP": (3.0, "REAL32"),  # m/s
    "MPC_Z_VEL_MAX_DN": (1.5, "REAL32"),  # m/s
    "MPC_LAND_SPEED": (0.7, "REAL32"),  # m/s
    "MPC_TKO_SPEED": (1.5, "REAL32"),  # m/s
    "COM_DISARM_LAND": (2.0, "REAL32"),  # s after landing; <= 0 disables
    "COM_DISARM_PRFLT": (10.0, "REAL32"),  # s after arming without takeoff; <= 0 disables
}

# Offboard-loss actions this SITL implements (PX4's COM_OBL_RC_ACT values).
OBL_POSCTL = 0
OBL_LAND = 4
OBL_HOLD = 5

_RANGES: dict[str, tuple[float, float]] = {
    "COM_OF_LOSS_T": (0.0, 60.0),
    "MIS_TAKEOFF_ALT": (0.0, 100.0),
    "MPC_XY_VEL_MAX": (0.0, 20.0),
    "MPC_Z_VEL_MAX_UP": (0.5, 8.0),
    "MPC_Z_VEL_MAX_DN": (0.5, 4.0),
    "MPC_LAND_SPEED": (0.6, 4.0),
    "MPC_TKO_SPEED": (1.0, 5.0),
    "COM_DISARM_LAND": (-1.0, 20.0),
    "COM_DISARM_PRFLT": (-1.0, 1000.0),
}


def validate_param(name: str, value: float) -> str | None:
    """Why ``value`` is not acceptable for parameter ``name``, or None if it is."""
    if name not in DEFAULT_PARAMS:
        return f"unknown parameter {name}"
    if not math.isfinite(value):
        return f"{name} must be finite"
    kind = DEFAULT_PARAMS[name][1]
    if kind == "INT32" and value != int(value):
        return f"{name} must be an integer"
    if name == "COM_OBL_RC_ACT":
        if int(value) not in (OBL_POSCTL, OBL_LAND, OBL_HOLD):
            return "COM_OBL_RC_ACT: only 0 (Position), 4 (Land) and 5 (Hold) are supported"
        return None
    lo, hi = _RANGES[name]
    if not lo <= value <= hi:
        return f"{name} must be in [{lo:g}, {hi:g}]"
    return None


def default_values() -> dict[str, float]:
    """A fresh parameter store holding the defaults."""
    return {name: float(v) for name, (v, _) in DEFAULT_PARAMS.items()}
