"""The pure part of one servo step: telemetry + features -> NMPC state, and NMPC input ->
the setpoint the link streams. Frames: V is the virtual camera (yaw of the vehicle, no
roll/pitch); NED for what the autopilot receives.
"""

from __future__ import annotations

import math

import numpy as np

from companion.control.model import f_numpy, step_numpy
from companion.control.setpoints import attitude_target, rz, velocity_target
from companion.link.setpoints import AttitudeSetpoint, Setpoint, VelocitySetpoint


def state_vector(s: np.ndarray, v_ned: tuple[float, float, float], yaw: float) -> np.ndarray:
    """x = (s1, s2, s3, s4, v^v) with v^v = Rz(psi)^T v^n (m/s, V)."""
    v_v = rz(yaw).T @ np.asarray(v_ned, dtype=float)
    return np.concatenate([np.asarray(s, dtype=float), v_v])


def predict_features(x: np.ndarray, u: np.ndarray, dt_s: float, z_star: float) -> np.ndarray:
    """x with its features s propagated ``dt_s`` seconds (the frame's age) under input ``u``.

    The velocity is left as measured: telemetry is fresher than the frame.
    """
    if dt_s <= 0.0:
        return x
    ahead = step_numpy(x, u, z_star, dt_s, 1)
    return np.concatenate([ahead[:4], x[4:]])


G = 9.8


def measured_accel_v(
    q: tuple[float, float, float, float], yaw: float, thrust_per_mass: float
) -> np.ndarray:
    """h (m/s^2, V) the vehicle's attitude ``q`` produces now at collective ``thrust_per_mass``:
    ``g e3 - Rz(psi)^T R(q) e3 T/m`` (SPEC.md section 4)."""
    w, x, y, z = q
    bz = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    return np.array([0.0, 0.0, G]) - (rz(yaw).T @ bz) * thrust_per_mass


class VerticalLag:
    """Internal model of the vertical acceleration the vehicle delivers (m/s^2, V z): the
    commanded h3 through a first-order lag of ``tau_s`` (motors, and in velocity output the
    autopilot's vertical velocity loop). Nothing measures it directly (the velocity estimate
    would have to be differentiated), so the commands it was given are replayed."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self._value = 0.0
        self._command = 0.0
        self._t_us: int | None = None

    def reset(self) -> None:
        """At rest (hover): no vertical acceleration, nothing commanded."""
        self._value, self._command, self._t_us = 0.0, 0.0, None

    def at(self, t_us: int) -> float:
        """The modelled acceleration at autopilot time ``t_us`` (us)."""
        if self._t_us is None or self.tau_s <= 0.0:
            return self._command
        dt_s = max(t_us - self._t_us, 0) / 1e6
        return self._command + (self._value - self._command) * math.exp(-dt_s / self.tau_s)

    def command(self, t_us: int, h3: float) -> None:
        """A new commanded h3 (m/s^2, V z) takes over at ``t_us``."""
        self._value = self.at(t_us)
        self._command, self._t_us = float(h3), t_us


def predict_settled(
    x: np.ndarray,
    u: np.ndarray,
    a_now: np.ndarray,
    tau_s: np.ndarray,
    dt_s: float,
    z_star: float,
    velocity_age_s: float = 0.0,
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
    """
    u = np.asarray(u, dtype=float)
    tau = np.asarray(tau_s, dtype=float)
    lead = np.array(x, dtype=float)
    u_now = np.array([a_now[0], a_now[1], a_now[2], u[3]], dtype=float)
    rate = f_numpy(lead, u_now, z_star)
    lead[:3] += tau * rate[:3]
    lead[4:] += (tau + max(velocity_age_s, 0.0)) * rate[4:]
    return step_numpy(lead, u, z_star, dt_s, 2) if dt_s > 0.0 else lead


BRAKE_TIME_S = 0.5


def brake_input(x: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """An input that holds: h = -v^v / BRAKE_TIME_S (m/s^2, V) saturated to U, no yaw rate.

    What the loop flies while it has no plan (the first solve still running): the vehicle
    stays where it is, level, with the target where it was in the image."""
    u = np.zeros(4)
    u[:3] = -np.asarray(x[4:7], dtype=float) / BRAKE_TIME_S
    return np.clip(u, -np.asarray(u_max, dtype=float), np.asarray(u_max, dtype=float))


def setpoint_for(
    u: np.ndarray,
    x: np.ndarray,
    yaw: float,
    mode: str,
    delta_s: float,
    hover_thrust: float,
    v_max: np.ndarray | None = None,
) -> Setpoint:
    """The link setpoint of NMPC input u = (h (m/s^2, V), psidot (rad/s)) (SPEC.md section 4);
    ``v_max`` (m/s, V) caps a velocity target (:func:`velocity_target`)."""
    h, psidot = np.asarray(u[:3], dtype=float), float(u[3])
    if mode == "attitude":
        a = attitude_target(h, psidot, yaw, delta_s, hover_thrust)
        return AttitudeSetpoint(a.q, a.yaw_rate, a.thrust_normalized)
    v = velocity_target(h, psidot, yaw, x[4:7], delta_s, v_max)
    return VelocitySetpoint(
        tuple(float(c) for c in v.v_ned),  # type: ignore[arg-type]
        tuple(float(c) for c in v.accel_ned),  # type: ignore[arg-type]
        v.yaw_rate,
    )
