"""Quad X mixer: collective thrust and normalized torques -> four normalized motor commands.

Rotor order and spins as PX4's quad X (1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW), body FRD. A normalized torque of 1 is the torque of a differential of half
the motor range on every rotor (roll: 2 a f_max with a the arm's lateral offset), so the rate
gains are in PX4's normalized units whatever the vehicle size.
"""

from __future__ import annotations

# Per rotor: (roll, pitch, yaw) factors. Roll torque is -y f (right rotors roll left),
# pitch torque x f (front rotors pitch up), yaw torque spin k f (CCW rotors yaw right).
_ROLL = (-1.0, 1.0, 1.0, -1.0)
_PITCH = (1.0, -1.0, 1.0, -1.0)
# yaw factors (1, 1, -1, -1) are written out in mix(): CCW rotors 1, 2 yaw right


def mix(thrust: float, roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Motor commands in [0, 1] for normalized collective ``thrust`` in [0, 1] and normalized
    body torques (FRD) in [-1, 1].

    Saturation as PX4 with air-mode for roll/pitch: roll and pitch are kept (scaled down only
    if their spread exceeds the motor range) by shifting the collective, and yaw gets whatever
    headroom is left.
    """
    r1 = 0.5 * (_ROLL[0] * roll + _PITCH[0] * pitch)
    r2 = 0.5 * (_ROLL[1] * roll + _PITCH[1] * pitch)
    r3 = 0.5 * (_ROLL[2] * roll + _PITCH[2] * pitch)
    r4 = 0.5 * (_ROLL[3] * roll + _PITCH[3] * pitch)
    hi = max(r1, r2, r3, r4)
    lo = min(r1, r2, r3, r4)
    spread = hi - lo
    if spread > 1.0:
        s = 1.0 / spread
        r1, r2, r3, r4, hi, lo = r1 * s, r2 * s, r3 * s, r4 * s, hi * s, lo * s
    c = thrust
    if c + hi > 1.0:
        c = 1.0 - hi
    if c + lo < 0.0:
        c = -lo
    m1, m2, m3, m4 = c + r1, c + r2, c + r3, c + r4
    y = 0.5 * yaw
    if y != 0.0:
        # yaw adds +y to motors 1, 2 and -y to 3, 4: scale it into the remaining headroom
        ay = abs(y)
        if y > 0.0:
            room = min(1.0 - m1, 1.0 - m2, m3, m4)
        else:
            room = min(m1, m2, 1.0 - m3, 1.0 - m4)
        if room < ay:
            y = room if y > 0.0 else -room
            if room < 0.0:
                y = 0.0
        m1, m2, m3, m4 = m1 + y, m2 + y, m3 - y, m4 - y
    return (
        0.0 if m1 < 0.0 else (1.0 if m1 > 1.0 else m1),
        0.0 if m2 < 0.0 else (1.0 if m2 > 1.0 else m2),
        0.0 if m3 < 0.0 else (1.0 if m3 > 1.0 else m3),
        0.0 if m4 < 0.0 else (1.0 if m4 > 1.0 else m4),
    )
