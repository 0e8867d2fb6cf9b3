"""State bounds a solve can meet from where the vehicle is: the braking envelope.

The tightened boxes of the design bound x_1..x_N hard. From a state outside them (the target
seen beyond the virtual-image box after a takeoff, a start at 6 m above a box of 4, a
velocity the autopilot overshot to) no trajectory meets them, the problem is infeasible and
every solver fails on it. Instead each solve bounds stage k by the larger of the design's
bound and what the *braking trajectory* from x_0 reaches there: every velocity component
decelerated at ``BRAKE_FRACTION`` of its input bound, no yaw rate. Since that trajectory is
always feasible, so is the problem; where it stays inside the design's boxes the bounds are
the design's, unchanged, and the tightening's guarantee holds as designed. Outside, the bound a
component gets is where braking takes it: it never has to grow, the cost brings it in, and
the real-image rows (not these boxes) keep the target in view. A start inside the boxes, with
its velocity inside its bound, keeps the design's bounds even where braking would leave them:
the design's own domain, where the fallback answers an infeasible solve as before.
"""

from __future__ import annotations

import numpy as np

# Of h_max: the rest covers the yaw-rate coupling terms of the velocity equations
# (|psidot v| <= 0.3 * 0.5 = 0.15 m/s^2 against h_max = 2 in the SITL profile).
BRAKE_FRACTION = 0.8
# Bounds are widened by this much more (units of each state) so that the braking
# trajectory is strictly inside them and an SQP step started on it is not at a bound.
SLACK = 1e-3


def outside(x0: np.ndarray, x_max: np.ndarray) -> np.ndarray:
    """(7,) bool: the components the braking envelope widens, those of ``x0`` (7,) outside
    X (``x_max``, (7,)), and each s_i whose velocity v_i is (it cannot be braked within the
    design's assumptions)."""
    out = np.abs(np.asarray(x0, dtype=float)) > x_max
    out[:3] |= out[4:7]
    return out


def braking_bounds(
    x0: np.ndarray,
    bounds: np.ndarray,
    z_star: float,
    delta_s: float,
    h_max: np.ndarray,
) -> np.ndarray:
    """(N+1, 7) bounds |x_k,i| <= B[k, i]: ``bounds`` (the design's, (N+1, 7), row k for
    prediction step k) widened where the braking trajectory from ``x0`` (7,: s, v^v in m/s,
    V) passes beyond them, for the components :func:`outside` names. ``z_star`` (m),
    ``delta_s`` (s), ``h_max`` (3,, m/s^2, V).

    Braking decelerates each velocity component by a = BRAKE_FRACTION h_max per second,
    held over each sampling interval as the NMPC holds its inputs, the last one less so that
    it stops at the interval's end: |v_k+1| = max(|v_k| - a delta, 0). The image moments
    s1..s3 move by -v/z* (no yaw rate, so exactly the trapezoid of the velocity): their
    magnitude grows while the velocity points outward, and keeps what it had otherwise.
    s4 (yaw) is held."""
    x0 = np.asarray(x0, dtype=float)
    b = np.asarray(bounds, dtype=float)
    k = np.arange(b.shape[0])[:, None]
    a_dt = BRAKE_FRACTION * np.asarray(h_max, dtype=float) * delta_s
    speed = np.maximum(np.abs(x0[4:7]) - k * a_dt, 0.0)  # (N+1, 3) at the stages
    travel = np.zeros_like(speed)  # m along each V axis, signed with the velocity
    np.cumsum((speed[1:] + speed[:-1]) * (0.5 * delta_s), axis=0, out=travel[1:])
    s_abs = np.abs(x0[:3] - np.sign(x0[4:7]) * travel / z_star)
    reach = np.empty_like(b)
    np.maximum.accumulate(np.maximum(s_abs, np.abs(x0[:3])), axis=0, out=reach[:, :3])
    reach[:, 3] = abs(x0[3])
    reach[:, 4:] = speed
    reach += SLACK
    return np.where(outside(x0, b[0]) & (reach > b), reach, b)
