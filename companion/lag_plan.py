"""What ``companion calibrate-lag`` flies, as pure functions: the step schedule, the setpoint
of each moment, the safety limits, and whether it may take the vehicle at all.

Frames: attitudes are ZYX Euler angles (rad) of body FRD in NED at the heading held at the
start; positions and velocities NED (m, m/s); thrust is the autopilot's normalized collective
(0..1). Durations are seconds of the autopilot's clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

G = 9.8
MAX_TILT_DEG = 10.0  # a calibration needs a few degrees; more is a flight, not a test

# Altitude hold on the collective during tilt steps (the profile's hover thrust is itself a
# CALIBRATE value, and a 5 % error climbs or sinks 0.5 m/s^2): a PD on the height error of
# natural frequency 1 rad/s, critically damped, ten times slower than the attitude loop.
ALT_KP = 1.0  # 1/s^2
ALT_KD = 2.0  # 1/s
ALT_CORRECTION_MAX = 0.15  # fraction of the hover thrust

# Recentring between step pairs: back to the start point on the autopilot's velocity loop.
RECENTRE_GAIN = 1.0  # 1/s
RECENTRE_SPEED_MAX = 0.8  # m/s
RECENTRE_NEAR_M = 0.3
RECENTRE_SLOW_M_S = 0.15
RECENTRE_MIN_S = 1.0
RECENTRE_MAX_S = 8.0
THRUST_DOUBLETS = 2  # thrust doublets by default (three fitted steps each)


@dataclass(frozen=True)
class Segment:
    """One piece of the schedule, held for ``duration_s``.

    ``attitude``: roll/pitch (rad) at the start heading with the thrust the altitude hold
    gives, plus ``thrust_offset`` (fraction of the hover thrust); with ``hold_altitude``
    False the collective stays where it was (thrust steps are open loop). ``recentre``:
    velocity setpoints back to the start point (at least RECENTRE_MIN_S, at most
    RECENTRE_MAX_S). ``step``: which response this segment's start is (``roll``, ``pitch``,
    ``thrust``), or None when nothing is fitted there.
    """

    kind: Literal["attitude", "recentre"]
    duration_s: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    thrust_offset: float = 0.0
    hold_altitude: bool = True
    step: str | None = None


def schedule(
    tilt_rad: float,
    steps: int,
    hold_s: float,
    thrust_fraction: float,
    doublets: int = THRUST_DOUBLETS,
) -> list[Segment]:
    """The calibration, in order: a level settle; per axis (roll, then pitch) ``steps`` tilt
    excursions of alternating sign (level -> +-tilt -> level: two fitted steps each), back to
    the start point after every pair (the +- pair cancels the velocity it builds, the recentre
    the drift); then ``doublets`` thrust doublets of alternating sign (+f, -f, 0, then -f, +f,
    0 of the hover thrust, ...; open loop: three fitted steps each; each doublet takes back
    the velocity it gains, the next the height it climbed), back to the start point after
    every pair and at the end."""
    if not 0.0 < tilt_rad <= math.radians(MAX_TILT_DEG):
        raise ValueError(f"tilt must be in (0, {MAX_TILT_DEG:g}] deg")
    if steps < 1 or doublets < 1 or hold_s <= 0.0 or not 0.0 < thrust_fraction < 0.5:
        raise ValueError(
            "need steps >= 1, doublets >= 1, hold_s > 0 and thrust_fraction in (0, 0.5)"
        )
    level = Segment("attitude", hold_s)
    recentre = Segment("recentre", RECENTRE_MAX_S)
    out = [level]
    for axis in ("roll", "pitch"):
        for i in range(steps):
            angle = tilt_rad if i % 2 == 0 else -tilt_rad
            tilt = {"roll_rad": angle} if axis == "roll" else {"pitch_rad": angle}
            out.append(Segment("attitude", hold_s, step=axis, **tilt))
            out.append(Segment("attitude", hold_s, step=axis))
            if i % 2 == 1 or i == steps - 1:
                out += [recentre, level]
    # Thrust: the collective is frozen (open loop) from a short level segment before a pair
    # of doublets on, which gives the first step its baseline; the pair is closed by a
    # recentre, so that a hover thrust not quite right drifts for two doublets at most.
    for i in range(doublets):
        if i % 2 == 0:
            if i > 0:
                out += [recentre, level]
            out.append(Segment("attitude", 0.5 * hold_s, hold_altitude=False))
        f = thrust_fraction if i % 2 == 0 else -thrust_fraction
        for offset in (f, -f, 0.0):
            out.append(Segment("attitude", hold_s, thrust_offset=offset, hold_altitude=False,
                               step="thrust"))  # fmt: skip
    out.append(recentre)
    return out


def altitude_correction(dz_m: float, vz_m_s: float) -> float:
    """Fraction of the hover thrust to add for a height error ``dz_m`` (m, NED: positive =
    below the start) and vertical velocity ``vz_m_s`` (m/s NED, positive = sinking)."""
    c = (ALT_KP * dz_m + ALT_KD * vz_m_s) / G
    return max(-ALT_CORRECTION_MAX, min(ALT_CORRECTION_MAX, c))


def attitude_thrust(
    hover: float, correction: float, offset: float, roll: float, pitch: float
) -> float:
    """Normalized collective: the hover thrust scaled by the altitude ``correction`` and the
    step ``offset`` (fractions), divided by the tilt's cosine so a tilt does not sink."""
    t = hover * (1.0 + correction + offset) / (math.cos(roll) * math.cos(pitch))
    return max(0.0, min(1.0, t))


def recentre_velocity(
    position_ned: tuple[float, float, float], start_ned: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Velocity setpoint (m/s NED) back to ``start_ned``: proportional, capped in norm."""
    v = [RECENTRE_GAIN * (s - p) for p, s in zip(position_ned, start_ned, strict=True)]
    n = math.sqrt(sum(c * c for c in v))
    k = min(1.0, RECENTRE_SPEED_MAX / n) if n > 0 else 1.0
    return (v[0] * k, v[1] * k, v[2] * k)


def recentred(
    position_ned: tuple[float, float, float],
    start_ned: tuple[float, float, float],
    velocity_ned: tuple[float, float, float],
    elapsed_s: float,
) -> bool:
    """A recentre segment is over: near the start and slow, after at least RECENTRE_MIN_S."""
    far = math.dist(position_ned, start_ned)
    speed = math.sqrt(sum(c * c for c in velocity_ned))
    return elapsed_s >= RECENTRE_MIN_S and far < RECENTRE_NEAR_M and speed < RECENTRE_SLOW_M_S


@dataclass(frozen=True)
class Limits:
    """Beyond these the calibration stops and hands the vehicle back: the tilt (rad) of the
    largest step plus a margin, the distance (m) from the start point, the speed (m/s)."""

    tilt_rad: float
    horizontal_m: float
    vertical_m: float
    speed_m_s: float


def limits_for(tilt_rad: float, hold_s: float) -> Limits:
    """Limits that a healthy response never reaches: a +- excursion pair travels about
    2 g tan(tilt) hold^2 (1.0 m at 3 deg and 1 s); twice that plus 2 m, and the speed it
    reaches (g tan(tilt) hold) twice plus 1 m/s."""
    a = G * math.tan(tilt_rad)
    return Limits(
        tilt_rad=tilt_rad + math.radians(10.0),
        horizontal_m=4.0 * a * hold_s**2 + 2.0,
        vertical_m=2.0,
        speed_m_s=2.0 * a * hold_s + 1.0,
    )


def outside_limits(
    lim: Limits,
    roll: float,
    pitch: float,
    position_ned: tuple[float, float, float],
    start_ned: tuple[float, float, float],
    velocity_ned: tuple[float, float, float],
) -> str | None:
    """Why the vehicle is outside ``lim`` (for the operator), or None."""
    if max(abs(roll), abs(pitch)) > lim.tilt_rad:
        return (
            f"tilt {math.degrees(max(abs(roll), abs(pitch))):.1f} deg beyond"
            f" {math.degrees(lim.tilt_rad):.1f} deg"
        )
    dx, dy, dz = (p - s for p, s in zip(position_ned, start_ned, strict=True))
    if math.hypot(dx, dy) > lim.horizontal_m:
        return f"{math.hypot(dx, dy):.1f} m from the start point (limit {lim.horizontal_m:.1f} m)"
    if abs(dz) > lim.vertical_m:
        return f"height changed by {abs(dz):.1f} m (limit {lim.vertical_m:.1f} m)"
    speed = math.sqrt(sum(c * c for c in velocity_ned))
    if speed > lim.speed_m_s:
        return f"speed {speed:.1f} m/s (limit {lim.speed_m_s:.1f} m/s)"
    return None


def start_action(auto: bool, armed: bool, in_air: bool) -> Literal["fly", "take_off"] | str:
    """``fly`` when the vehicle is flying, ``take_off`` when it is landed, disarmed and the
    profile allows arming (``supervisor.auto``, the daemon's rule); otherwise why not."""
    if armed and in_air:
        return "fly"
    if not armed and not in_air and auto:
        return "take_off"
    if not auto:
        return (
            "the vehicle is not flying and the profile does not allow arming"
            " (supervisor.auto is false): arm, take off and hover, then run this again"
        )
    return "the vehicle is armed on the ground: disarm it (or take off and hover) first"


@dataclass(frozen=True)
class StepSpec:
    """A fitted step: ``axis`` (``roll``, ``pitch`` or ``thrust``), the command change's time
    ``t_step_us`` and the next one's ``t_end_us`` (autopilot us; None: the data's end), how
    much settled time before it to use (``pre_us``), and the size ``amplitude`` (rad; for
    thrust the m/s^2 NED z it should give: -g times the change in hover-thrust fraction)."""

    axis: str
    t_step_us: int
    t_end_us: int | None
    pre_us: int
    amplitude: float


PRE_S = 0.3  # settled samples before a step


def step_specs(segments: list[Segment], starts_us: list[int | None]) -> list[StepSpec]:
    """The steps of a flown schedule, from when each segment's first setpoint left."""
    out = []
    for i, seg in enumerate(segments):
        if seg.step is None or i == 0 or starts_us[i] is None:
            continue
        prev = segments[i - 1]
        if seg.step == "thrust":
            amplitude = -G * (seg.thrust_offset - prev.thrust_offset)
        elif seg.step == "roll":
            amplitude = seg.roll_rad - prev.roll_rad
        else:
            amplitude = seg.pitch_rad - prev.pitch_rad
        end = starts_us[i + 1] if i + 1 < len(segments) else None
        pre = int(min(PRE_S, 0.5 * prev.duration_s) * 1e6)
        out.append(StepSpec(seg.step, int(starts_us[i]), end, pre, amplitude))  # type: ignore[arg-type]
    return out
