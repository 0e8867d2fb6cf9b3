"""The pure part of one servo step: telemetry + features -> NMPC state, and NMPC input ->
the setpoint the link streams. Frames: V is the virtual camera (yaw of the vehicle, no
roll/pitch); NED for what the autopilot receives.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion.control.model import f_numpy, step_numpy
from companion.control.setpoints import attitude_target, rz, velocity_target
from companion.link.setpoints import AttitudeSetpoint, Setpoint, VelocitySetpoint


def state_vector(s: np.ndarray, v_ned: tuple[float, float, float], yaw: float) -> np.ndarray:
    """x = (s1, s2, s3, s4, v^v) with v^v = Rz(psi)^T v^n (m/s, V)."""
    v_v = rz(yaw).T @ np.asarray(v_ned, dtype=float)
    return np.concatenate([np.asarray(s, dtype=float), v_v])


def displacement_ned(
    samples: Sequence[tuple[int, tuple[float, float, float]]], t0_us: int, t1_us: int
) -> np.ndarray:
    """How far (m, NED) the vehicle moved from ``t0_us`` to ``t1_us`` by its own velocity
    estimate: ``samples`` (time us ascending, v NED m/s) integrated piecewise linearly; past
    the newest sample its velocity is held, before the oldest the oldest's."""
    if t1_us <= t0_us or not samples:
        return np.zeros(3)
    # Only the samples from the last one at or before t0 on matter: a few of the hundreds
    # kept (converting them all cost 0.1 ms a tick, on the latency's path).
    tail = []
    for sample in reversed(samples):
        tail.append(sample)
        if sample[0] <= t0_us:
            break
    tail.reverse()
    t = np.array([s[0] for s in tail], dtype=float)
    v = np.array([s[1] for s in tail], dtype=float)
    inner = (t > t0_us) & (t < t1_us)
    knots = np.concatenate([[t0_us], t[inner], [t1_us]])
    vel = np.column_stack([np.interp(knots, t, v[:, i]) for i in range(3)])
    dt = np.diff(knots) / 1e6
    return ((vel[1:] + vel[:-1]) / 2 * dt[:, None]).sum(axis=0)


def bridge_features(
    s: np.ndarray, dp_ned: np.ndarray, yaw_then: float, yaw_now: float, z_star: float
) -> np.ndarray:
    """Features ``s`` measured at yaw ``yaw_then`` (rad) brought to now, the vehicle having
    moved ``dp_ned`` (m, NED) and turned to ``yaw_now`` since: exact kinematics of the moments
    (docs/model.md section 3: s1, s2 = x_g^v / z*, s3 = height / z*, s4 = yaw offset), no input
    history and no model, so a frame 0.1 s old costs nothing but the estimate's own error."""
    s = np.asarray(s, dtype=float)
    dp = np.asarray(dp_ned, dtype=float)
    to_target = rz(yaw_then)[:2, :2] @ (s[:2] * z_star) - dp[:2]  # NED, vehicle -> target
    out = np.empty(4)
    out[:2] = rz(yaw_now)[:2, :2].T @ to_target / z_star
    out[2] = s[2] - dp[2] / z_star  # NED z is down: moving down lowers the height
    d_yaw = math.remainder(yaw_now - yaw_then, math.tau)
    out[3] = s[3] - d_yaw
    return out


G = 9.8


def measured_accel_v(
    q: tuple[float, float, float, float], yaw: float, thrust_per_mass: float
) -> np.ndarray:
    """h (m/s^2, V) the vehicle's attitude ``q`` produces now at collective ``thrust_per_mass``:
    ``g e3 - Rz(psi)^T R(q) e3 T/m`` (docs/model.md section 4)."""
    w, x, y, z = q
    bz = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    return np.array([0.0, 0.0, G]) - (rz(yaw).T @ bz) * thrust_per_mass


JERK_BASELINE_US = 20_000


def horizontal_jerk_v(
    samples: Sequence[tuple[int, tuple[float, float, float, float]]],
    yaw: float,
    thrust_per_mass: float,
    baseline_us: int = JERK_BASELINE_US,
) -> np.ndarray:
    """a' (m/s^3, V; vertical 0) of the horizontal acceleration the attitude produces: the
    change of :func:`measured_accel_v` from the attitude ``baseline_us`` before the newest
    sample to the newest, at the collective and yaw of now. ``samples`` (time us, q) oldest
    first. 20 ms: 0.002 rad of attitude noise then makes 1.4 m/s^3 of jerk noise (a few mm/s
    in W), and the estimate lags by 10 ms. Zero when the history is shorter than that."""
    if len(samples) < 2:
        return np.zeros(3)
    t_new, q_new = samples[-1]
    old = next((sample for sample in reversed(samples) if t_new - sample[0] >= baseline_us), None)
    if old is None:
        return np.zeros(3)
    t_old, q_old = old
    da = measured_accel_v(q_new, yaw, thrust_per_mass) - measured_accel_v(
        q_old, yaw, thrust_per_mass
    )
    jerk = da / ((t_new - t_old) / 1e6)
    jerk[2] = 0.0  # the vertical acceleration is modelled from the commands (VerticalLag)
    return jerk


class VerticalLag:
    """Internal model of the vertical acceleration the vehicle delivers (m/s^2, V z): each
    commanded h3 takes over ``delay_s`` after it was commanded (the pure delay the servo also
    predicts over: link, autopilot step) and is followed through a first-order lag of
    ``tau_s`` (motors, and in velocity output the autopilot's vertical velocity loop).
    Nothing measures it directly (the velocity estimate would have to be differentiated), so
    the commands it was given are replayed. Times are autopilot us, non-decreasing."""

    def __init__(self, tau_s: float, delay_s: float = 0.0) -> None:
        self.tau_s = tau_s
        self.delay_us = round(delay_s * 1e6)
        self.reset()

    def reset(self) -> None:
        """At rest (hover): no vertical acceleration, nothing commanded."""
        # The response from _t_us on: it starts at _value and heads for _command.
        self._value, self._command, self._t_us = 0.0, 0.0, None
        self._pending: list[tuple[int, float]] = []  # (takes over at us, h3) not yet acting

    def _follow(self, value: float, command: float, dt_us: float) -> float:
        if self.tau_s <= 0.0:
            return command
        return command + (value - command) * math.exp(-max(dt_us, 0.0) / 1e6 / self.tau_s)

    def at(self, t_us: int) -> float:
        """The modelled acceleration at autopilot time ``t_us`` (us)."""
        value, command, t0 = self._value, self._command, self._t_us
        for t_on, h3 in self._pending:
            if t_on > t_us:
                break
            value = value if t0 is None else self._follow(value, command, t_on - t0)
            command, t0 = h3, t_on
        return value if t0 is None else self._follow(value, command, t_us - t0)

    def command(self, t_us: int, h3: float) -> None:
        """A new h3 (m/s^2, V z) commanded at ``t_us``: it acts from ``t_us + delay_s``."""
        # Fold the commands that act by now into the state; keep the later ones pending.
        while self._pending and self._pending[0][0] <= t_us:
            t_on, h = self._pending.pop(0)
            if self._t_us is not None:
                self._value = self._follow(self._value, self._command, t_on - self._t_us)
            self._command, self._t_us = h, t_on
        self._pending.append((t_us + self.delay_us, float(h3)))


def window_mean_velocity(
    samples: Sequence[tuple[int, tuple[float, float, float]]], window_us: int
) -> tuple[np.ndarray, float] | None:
    """The mean (m/s, NED) of the velocity samples ``(time us, v)`` of the last ``window_us``
    up to the newest, and how long before the newest sample the mean of their times lies
    (s); None without samples. The mean has the noise of one sample over the square root of
    their number; the caller brings it forward by that age."""
    if not samples:
        return None
    t_new = samples[-1][0]
    times, values = [], []
    for t, v in reversed(samples):
        if t_new - t > window_us:
            break
        times.append(t)
        values.append(v)
    return np.mean(values, axis=0), (t_new - sum(times) / len(times)) / 1e6


def predict_settled(
    x: np.ndarray,
    u: np.ndarray,
    a_now: np.ndarray,
    tau_s: np.ndarray,
    dt_s: float,
    z_star: float,
    velocity_age_s: float = 0.0,
    jerk_now: np.ndarray | None = None,
    tau2_s2: np.ndarray | None = None,
) -> np.ndarray:
    """The NMPC's initial state: x in the inner loops' *settled* coordinates, ``dt_s``
    seconds ahead under the last input ``u``.

    The inner loops make each axis of the acceleration a follow the commanded h with a lag of
    time constant ``tau_s`` (s, per V axis; a' = (h - a)/tau). Then W = v + tau a and
    P = p + tau v obey P' = W, W' = h exactly: the NMPC's own model, with no lag. Handing the
    NMPC (P, W) instead of the measured (p, v) makes its prediction exact for such loops, and
    the true velocity, a first-order low pass of W, never leaves a bound that W keeps. Without
    it the NMPC sees v, not the tau a still stored in the tilt and the thrust, and overshoots
    every velocity bound by that much. ``a_now`` (m/s^2, V): the acceleration now (from the
    measured attitude horizontally, :class:`VerticalLag` vertically); s1, s2, s3 lead by
    tau s' (s' from the model at ``a_now``). ``velocity_age_s``: how old the measured velocity
    is (the telemetry's own timestamp); it is brought up to now with the same acceleration.
    ``dt_s``: the pure delay before a new command acts (solve and transport).

    A second-order loop, a = h / (1 + T1 s + T2 s^2) per axis with T1 = ``tau_s`` and T2 =
    ``tau2_s2`` (s^2, per V axis), settles in W = v + T1 a + T2 a' (W' = h again) and
    P = p + T1 v + T2 a: ``jerk_now`` (m/s^3, V) is a' now, from the attitude's change
    (:func:`horizontal_jerk_v`). Without them (or T2 = 0) the lag is of first order.
    """
    u = np.asarray(u, dtype=float)
    tau = np.asarray(tau_s, dtype=float)
    lead = np.array(x, dtype=float)
    u_now = np.array([a_now[0], a_now[1], a_now[2], u[3]], dtype=float)
    rate = f_numpy(lead, u_now, z_star)
    lead[:3] += tau * rate[:3]
    lead[4:] += (tau + max(velocity_age_s, 0.0)) * rate[4:]
    if jerk_now is not None and tau2_s2 is not None:
        tau2 = np.asarray(tau2_s2, dtype=float)
        # s'' = -v'/z* for s1..s3 (the yaw-rate terms' derivatives are second order small).
        lead[:3] -= tau2 * rate[4:] / z_star
        lead[4:] += tau2 * np.asarray(jerk_now, dtype=float)
    return step_numpy(lead, u, z_star, dt_s, 2) if dt_s > 0.0 else lead


def plan_step(elapsed_us: float, delta_us: float, steps: int) -> int | None:
    """Which input of a plan acts ``elapsed_us`` after the plan was made: input k is held over
    [k delta, (k + 1) delta), so k = floor(elapsed / delta); None before the plan or once its
    ``steps`` inputs are used up."""
    if elapsed_us < 0 or delta_us <= 0:
        return None
    k = int(elapsed_us // delta_us)
    return k if k < steps else None


def hold_safe_input(
    h_sent: np.ndarray,
    v_v: np.ndarray,
    d_v: np.ndarray,
    v_max: np.ndarray,
    hold_s: float,
) -> np.ndarray:
    """The input sent (4,: h m/s^2 in V, yaw rate) with each h axis clipped so that holding it
    for ``hold_s`` seconds from the velocity ``v_v`` (m/s, V), with the disturbance estimate
    ``d_v`` (m/s^2, V) acting too, keeps ``|v| <= v_max`` (m/s, V): an autopilot holds an
    attitude setpoint until the next one, and a companion starved of CPU (a loaded or slow
    computer: frozen for tens of ms, a CPU quota's 70 ms) sends the next one late. Never
    clipped inward beyond braking: the allowed range always contains the input that brings v
    back inside in ``hold_s``."""
    out = np.array(h_sent, dtype=float)
    v = np.asarray(v_v, dtype=float)
    lim = np.asarray(v_max, dtype=float)
    d = np.asarray(d_v, dtype=float)
    # v + (h + d) hold_s within [-lim, lim]  <=>  h within [(-lim - v)/T - d, (lim - v)/T - d]
    hi = (lim - v) / hold_s - d
    lo = (-lim - v) / hold_s - d
    out[:3] = np.clip(out[:3], np.minimum(lo, hi), np.maximum(hi, lo))
    return out


def starved_hold_s(hold_safe_s: float, delta_s: float, gap_s: float) -> float:
    """How long (s) an input sent now may have to be held: ``hold_safe_s`` (one sampling
    interval ``delta_s`` and the autopilot's lag) stretched by how much the recent gaps
    between the inputs sent, ``gap_s`` (autopilot s), have exceeded ``delta_s``. A companion
    starved of CPU sends its next input late by about what it was late before (a CPU quota
    freezes it every period), so the input must stay safe for that long too."""
    return hold_safe_s + max(gap_s - delta_s, 0.0)


def setpoint_for(
    u: np.ndarray,
    x: np.ndarray,
    yaw: float,
    mode: str,
    delta_s: float,
    hover_thrust: float,
    v_max: np.ndarray | None = None,
    v_error_v: np.ndarray | None = None,
    u_moves: np.ndarray | None = None,
) -> Setpoint:
    """The link setpoint of NMPC input u = (h (m/s^2, V), psidot (rad/s)) (docs/model.md
    section 5); ``v_max`` (m/s, V) caps a velocity target and ``v_error_v`` (m/s, V) is the
    autopilot's velocity error when ``x`` has the true velocity (:func:`velocity_target`);
    ``u_moves``: the input the velocity target moves by, when it is not ``u`` (``u`` is then
    what the vehicle is sent, the NMPC's input less a disturbance estimate)."""
    h, psidot = np.asarray(u[:3], dtype=float), float(u[3])
    if mode == "attitude":
        a = attitude_target(h, psidot, yaw, delta_s, hover_thrust)
        return AttitudeSetpoint(a.q, a.yaw_rate, a.thrust_normalized)
    h_moves = h if u_moves is None else np.asarray(u_moves[:3], dtype=float)
    v = velocity_target(h_moves, psidot, yaw, x[4:7], delta_s, v_max, v_error_v, h)
    return VelocitySetpoint(
        tuple(float(c) for c in v.v_ned),  # type: ignore[arg-type]
        tuple(float(c) for c in v.accel_ned),  # type: ignore[arg-type]
        v.yaw_rate,
        due_in_s=delta_s,  # v_d is the velocity at the end of the interval
    )
