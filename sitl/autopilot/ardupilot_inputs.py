"""How ArduCopter reads two of its inputs: SET_ATTITUDE_TARGET's type_mask, the RC throttle.

Pure functions, as ArduCopter's source reads (written anew here):

- SET_ATTITUDE_TARGET in a GUIDED mode is dropped (ArduCopter re-initialises GUIDED and
  returns, so the last accepted target stays in force) when the thrust is ignored, when the
  quaternion is used but not of unit length (1e-3), or when the body rates are neither all
  ignored nor all given: since 2024 a mask that ignores only roll and pitch rate (3) is
  "ill-defined body rates". All rates ignored (7): the quaternion alone; all given (0): the
  quaternion plus body-rate feed-forward.
- The throttle stick of LOITER / ALT_HOLD is a climb rate: 0 in a dead band of ``THR_DZ``
  around mid stick, down to ``-PILOT_SPEED_DN`` (``PILOT_SPEED_UP`` when 0) at the bottom, up to
  ``+PILOT_SPEED_UP`` at the top. The SITL's default RC holds the throttle low, as ArduPilot
  SITL's does, until RC_CHANNELS_OVERRIDE moves it (overrides lapse after RC_OVERRIDE_TIME s).

Units: PWM in microseconds (1000..2000 over the throttle's range), climb rates m/s positive up,
cm/s where the parameter is ArduCopter's.
"""

from __future__ import annotations

import math

IGNORE_ROLL_RATE = 1
IGNORE_PITCH_RATE = 2
IGNORE_YAW_RATE = 4
IGNORE_THRUST = 64
IGNORE_ATTITUDE = 128
IGNORE_BODY_RATES = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE

THROTTLE_PWM_MIN = 1000.0  # the SITL's RC3 range (ArduPilot SITL's defaults)
THROTTLE_PWM_MAX = 2000.0
DEFAULT_THROTTLE_PWM = 1000.0  # no stick input: throttle low, as ArduPilot SITL's RC
HOVER_THROTTLE_PWM = 1500.0  # mid stick: a pilot holding a hover in LOITER / ALT_HOLD
THROTTLE_MID = 500.0  # mid stick in ArduCopter's 0..1000 throttle units


def attitude_target_dropped(type_mask: int, q: tuple[float, float, float, float]) -> str | None:
    """Why ArduCopter drops this SET_ATTITUDE_TARGET (re-inits GUIDED, keeps the last target),
    or None when it flies it."""
    if type_mask & IGNORE_THRUST:
        return "thrust ignored"
    if not type_mask & IGNORE_ATTITUDE:
        if not all(math.isfinite(c) for c in q):
            return "quaternion not finite"
        norm2 = sum(c * c for c in q)
        if abs(1.0 - norm2) > 1e-3:
            return "quaternion not of unit length"
    rates = type_mask & IGNORE_BODY_RATES
    if rates not in (0, IGNORE_BODY_RATES):
        return "body rates neither all ignored nor all given"
    return None


def throttle_control(pwm: float) -> float:
    """RC throttle PWM (us) -> ArduCopter's throttle in 0..1000."""
    span = THROTTLE_PWM_MAX - THROTTLE_PWM_MIN
    return min(1000.0, max(0.0, (pwm - THROTTLE_PWM_MIN) / span * 1000.0))


def pilot_climb_rate(
    pwm: float, speed_up_cms: float, speed_dn_cms: float, dead_zone: float
) -> float:
    """The climb rate (m/s, up) the throttle stick at ``pwm`` asks of LOITER / ALT_HOLD."""
    thr = throttle_control(pwm)
    dz = min(400.0, max(0.0, dead_zone))
    down = abs(speed_dn_cms) if speed_dn_cms != 0 else abs(speed_up_cms)
    top, bottom = THROTTLE_MID + dz, THROTTLE_MID - dz
    if thr < bottom:
        return down * (thr - bottom) / bottom / 100.0
    if thr > top:
        return speed_up_cms * (thr - top) / (1000.0 - top) / 100.0
    return 0.0


class RcThrottle:
    """The throttle stick: the SITL's default RC, or an RC_CHANNELS_OVERRIDE while it lasts."""

    def __init__(self, default_pwm: float = DEFAULT_THROTTLE_PWM) -> None:
        self.default_pwm = default_pwm
        self._override: float | None = None
        self._t_override = -math.inf

    def override(self, t: float, pwm: int) -> None:
        """RC_CHANNELS_OVERRIDE chan3_raw at time t: 0 releases the stick to the RC, 65535
        (UINT16_MAX) leaves it as it is, anything else holds it at that PWM."""
        if pwm == 65535:
            return
        if pwm == 0:
            self._override = None
            return
        self._override = float(pwm)
        self._t_override = t

    def pwm(self, t: float, timeout_s: float) -> float:
        """The throttle PWM at time t, as RC_OVERRIDE_TIME ``timeout_s`` reads: an override
        older than it has lapsed; 0 disables overrides; negative never lets them lapse."""
        if self._override is None or timeout_s == 0:
            return self.default_pwm
        if timeout_s < 0 or t - self._t_override < timeout_s:
            return self._override
        return self.default_pwm
