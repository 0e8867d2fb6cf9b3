"""Another simulator's ground truth, from its MAVLink messages to local NED samples (pure).

Two encodings are read:

- HIL_STATE_QUATERNION, as PX4 SIH sends it on its display link (and the bundled SITL on its
  own): ``time_usec`` (us of the autopilot's boot time), ``attitude_quaternion`` (w, x, y, z,
  body FRD -> NED), rates (rad/s FRD), ``lat``/``lon`` (degE7), ``alt`` (mm AMSL),
  ``vx``/``vy``/``vz`` (cm/s NED).
- SIM_STATE (ArduPilot's SITL, the bundled SITL's GCS link): ``q1..q4`` (w, x, y, z), gyro
  (rad/s FRD), ``vn``/``ve``/``vd`` (m/s NED), ``alt`` (m AMSL), the position in ``lat_int`` /
  ``lon_int`` (degE7) or in the float ``lat``/``lon`` (degrees by the MAVLink definition,
  degE7 in ArduPilot's SITL: told apart by magnitude). It has no time field: the caller stamps
  it (:mod:`sitl.follow.source`).

Local NED is a flat-earth tangent plane at an origin (its z = 0 is the origin's altitude), the
inverse of the bundled SITL's ``sitl.mavlink.telemetry.ned_to_geodetic``; over the few metres a
camera flight spans it differs from PX4's and ArduPilot's own projections by well under 1 mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sitl.mavlink.telemetry import EARTH_RADIUS_M

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

# Two stamps this close (s) are the same instant: below time_usec's resolution.
SAME_TIME_S = 1e-6
# |lat| or |lon| above this cannot be degrees: a float lat/lon field holding degE7.
DEGREES_LIMIT = 360.0


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 position: latitude and longitude (deg), altitude (m AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class GeoTruth:
    """One truth sample as the simulator sent it, before the local frame is chosen.

    ``t_s``: autopilot time since boot (s). ``velocity_ned`` (m/s), ``q`` (w, x, y, z) body FRD
    -> NED, unit; ``rates_frd`` (rad/s).
    """

    t_s: float
    where: Geodetic
    velocity_ned: Vec3
    q: Quat
    rates_frd: Vec3


@dataclass(frozen=True)
class TruthSample:
    """One truth sample in the local frame: ``position_ned`` (m) about the origin, the rest as
    :class:`GeoTruth`."""

    t_s: float
    position_ned: Vec3
    velocity_ned: Vec3
    q: Quat
    rates_frd: Vec3


def geodetic_to_ned(origin: Geodetic, where: Geodetic) -> Vec3:
    """Local NED (m) of ``where`` on the flat-earth tangent plane at ``origin``."""
    north = math.radians(where.lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    east = (
        math.radians(where.lon_deg - origin.lon_deg)
        * EARTH_RADIUS_M
        * math.cos(math.radians(origin.lat_deg))
    )
    return north, east, origin.alt_m - where.alt_m


def unit_quaternion(q: Sequence[float]) -> Quat:
    """``q`` (w, x, y, z) normalised; raise ValueError if it is zero or not finite."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 1e-6 and math.isfinite(n)):
        raise ValueError(f"attitude quaternion {tuple(q)} is not a rotation")
    return w / n, x / n, y / n, z / n


def from_hil_state_quaternion(msg: Any, t_s: float | None = None) -> GeoTruth:
    """The truth of a HIL_STATE_QUATERNION (units in the module docstring), stamped by its
    ``time_usec``, or ``t_s`` (s of autopilot time) when the caller has it from elsewhere."""
    return GeoTruth(
        t_s=msg.time_usec * 1e-6 if t_s is None else t_s,
        where=Geodetic(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3),
        velocity_ned=(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
        q=unit_quaternion(msg.attitude_quaternion),
        rates_frd=(float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)),
    )


def sim_state_latlon(msg: Any) -> tuple[float, float, str]:
    """SIM_STATE's (lat, lon) in degrees and where they came from.

    ``"int"``: ``lat_int``/``lon_int`` (degE7, exact to 11 mm), used whenever either is
    nonzero; ``"float_degE7"``: the float fields hold degE7 (ArduPilot's SITL); ``"float_deg"``:
    they hold degrees (MAVLink's definition). The float fields are float32: steps of about 0.4 m
    at 47 deg either way. Within 4 m of (0, 0) degE7 cannot be told from degrees by magnitude;
    there only ``lat_int``/``lon_int`` are unambiguous.
    """
    lat_int, lon_int = getattr(msg, "lat_int", 0) or 0, getattr(msg, "lon_int", 0) or 0
    if lat_int or lon_int:
        return lat_int * 1e-7, lon_int * 1e-7, "int"
    lat, lon = float(msg.lat), float(msg.lon)
    if max(abs(lat), abs(lon)) > DEGREES_LIMIT:
        return lat * 1e-7, lon * 1e-7, "float_degE7"
    return lat, lon, "float_deg"


def from_sim_state(msg: Any, t_s: float) -> GeoTruth:
    """The truth of a SIM_STATE, stamped ``t_s`` (s of autopilot time) by the caller."""
    lat, lon, _ = sim_state_latlon(msg)
    return GeoTruth(
        t_s=t_s,
        where=Geodetic(lat, lon, float(msg.alt)),
        velocity_ned=(float(msg.vn), float(msg.ve), float(msg.vd)),
        q=unit_quaternion((msg.q1, msg.q2, msg.q3, msg.q4)),
        rates_frd=(float(msg.xgyro), float(msg.ygyro), float(msg.zgyro)),
    )


def to_local(geo: GeoTruth, origin: Geodetic) -> TruthSample:
    """``geo`` in the local NED frame at ``origin``."""
    position = geodetic_to_ned(origin, geo.where)
    return TruthSample(geo.t_s, position, geo.velocity_ned, geo.q, geo.rates_frd)


def slerp(a: Quat, b: Quat, f: float) -> Quat:
    """Unit quaternion a fraction ``f`` in [0, 1] of the shortest rotation from ``a`` to ``b``."""
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if dot < 0.0:  # q and -q are one rotation: take the short way round
        b, dot = (-b[0], -b[1], -b[2], -b[3]), -dot
    if dot > 0.9995:  # nearly equal: the linear blend is exact to 1e-7 and avoids 0/0
        wa, wb = 1.0 - f, f
    else:
        theta = math.acos(dot)
        s = math.sin(theta)
        wa, wb = math.sin((1.0 - f) * theta) / s, math.sin(f * theta) / s
    return unit_quaternion([wa * a[k] + wb * b[k] for k in range(4)])


def _lerp(a: Sequence[float], b: Sequence[float], f: float) -> Vec3:
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))


def interpolate(a: TruthSample, b: TruthSample, t_s: float) -> TruthSample:
    """The truth at ``t_s`` between samples ``a`` and ``b`` (``a.t_s < b.t_s``): position,
    velocity and rates linear, attitude by slerp."""
    f = (t_s - a.t_s) / (b.t_s - a.t_s)
    return TruthSample(
        t_s,
        _lerp(a.position_ned, b.position_ned, f),
        _lerp(a.velocity_ned, b.velocity_ned, f),
        slerp(a.q, b.q, f),
        _lerp(a.rates_frd, b.rates_frd, f),
    )


def pose_at(history: Sequence[TruthSample], t_s: float, max_gap_s: float) -> TruthSample | None:
    """The truth at autopilot time ``t_s`` (s) from ``history`` (ascending in time).

    A sample at ``t_s`` (within 1 us) is returned as it is; between two samples at most
    ``max_gap_s`` apart it is interpolated. None when ``t_s`` is outside the history or falls
    in a longer gap: a frame is never made from truth that was not there.
    """
    for k in range(len(history) - 1, -1, -1):
        b = history[k]
        if abs(b.t_s - t_s) <= SAME_TIME_S:
            return b
        if b.t_s < t_s:
            if k == len(history) - 1:
                return None  # after the newest sample: that would be extrapolating
            after = history[k + 1]
            if after.t_s - b.t_s > max_gap_s:
                return None
            return interpolate(b, after, t_s)
    return None
