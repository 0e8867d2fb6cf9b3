"""Rigid-body quadrotor of the paper's eq. (1) (docs/model.md section 2) with rotor lag, drag on
the air-relative velocity (linear rotor drag and quadratic parasitic drag, docs/sitl-wind.md)
and ground contact.

One physics step (the order of PX4 SIH): read the motor commands, evolve the rotor thrusts
(first-order lag, solved exactly), integrate the rigid body with RK4 under the resulting
force and torques, resolve ground contact, and reconstruct what an accelerometer measures.

Frames: p, v in NED (m, m/s; z positive down, the ground is z = 0); q = (w, x, y, z) rotates
body FRD into NED; omega in body FRD (rad/s). Gravity g = 9.8 m/s^2 along +z NED.

The per-step math uses plain floats and tuples: numpy on 3-vectors costs about 1 us per
operation, which would make the 250 Hz physics slower than the 100x real time the SITL needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sitl.config import VehicleConfig
from sitl.vehicle.rotors import quad_x, wrench_rows

G = 9.8  # m/s^2, docs/model.md section 1


class Quadrotor:
    """Truth state: p (NED m), v (NED m/s), q = (w, x, y, z) rotating body FRD -> NED,
    omega (body FRD rad/s), rotor thrusts (N). Ground is z = 0 (NED, positive down).

    ``motor_cmd`` of :meth:`step` is normalized in [0, 1] per rotor (clamped) and the steady
    rotor thrust is ``cmd * rotor_thrust_max_n``, so a normalized collective command is linear
    in total thrust: ``thrust_normalized = hover_throttle * (T/m) / g``.
    """

    def __init__(
        self,
        cfg: VehicleConfig,
        position_ned: tuple[float, float, float],
        yaw_rad: float,
        hovering: bool,
    ) -> None:
        self.cfg = cfg
        self._m = cfg.mass_kg
        self._ixx, self._iyy, self._izz = (float(v) for v in cfg.inertia_kg_m2)
        if min(self._ixx, self._iyy, self._izz) <= 0.0:
            raise ValueError("inertia_kg_m2 must be positive on every axis")
        self._fmax = cfg.rotor_thrust_max_n
        self._tau_m = cfg.motor_time_constant_s
        self._drag = tuple(float(v) for v in cfg.linear_drag_n_s_m)
        # 0.5 rho CdA per body axis (N per (m/s)^2)
        self._quad = tuple(0.5 * cfg.air_density_kg_m3 * float(v) for v in cfg.drag_cd_area_m2)
        self.rotors = quad_x(cfg.arm_length_m)
        self._rows = wrench_rows(self.rotors, cfg.rotor_torque_coeff_m)
        self.hover_throttle = self._m * G / (4.0 * self._fmax)
        if self.hover_throttle >= 1.0:
            raise ValueError(
                f"rotors cannot lift the vehicle: hover throttle {self.hover_throttle:.2f} >= 1"
            )
        self._deriv = _make_deriv(
            self._m, self._drag, self._quad, (self._ixx, self._iyy, self._izz)
        )
        self._lag_dt = -1.0
        self._lag_half = self._lag_full = 0.0
        self.reset(position_ned, yaw_rad, hovering)

    # ------------------------------------------------------------------ state
    def reset(
        self, position_ned: tuple[float, float, float], yaw_rad: float, hovering: bool
    ) -> None:
        """Put the vehicle at rest at ``position_ned`` (NED m) with yaw ``yaw_rad``.

        ``hovering``: rotors already at hover thrust (an airborne start); otherwise rotors are
        stopped and a vehicle at or below z = 0 rests on the ground.
        """
        x, y, z = (float(c) for c in position_ned)
        if not hovering and z >= 0.0:
            z = 0.0
        self.position_ned = (x, y, z)
        self.velocity_ned = (0.0, 0.0, 0.0)
        h = 0.5 * yaw_rad
        self.quaternion = (math.cos(h), 0.0, 0.0, math.sin(h))
        self.rates_frd = (0.0, 0.0, 0.0)
        f = self.hover_throttle * self._fmax if hovering else 0.0
        self.rotor_thrust_n = (f, f, f, f)
        self.on_ground = (not hovering) and z >= 0.0
        self.specific_force_frd = (0.0, 0.0, -G)

    def set_state(
        self,
        position_ned: tuple[float, float, float],
        velocity_ned: tuple[float, float, float],
        quaternion: tuple[float, float, float, float],
        rates_frd: tuple[float, float, float],
        rotor_thrust_n: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Set the truth state directly (tests, scenario set-up); the vehicle is airborne."""
        n = math.sqrt(sum(c * c for c in quaternion))
        if not n > 0.0:
            raise ValueError("quaternion must be non-zero")
        self.position_ned = tuple(float(c) for c in position_ned)  # type: ignore[assignment]
        self.velocity_ned = tuple(float(c) for c in velocity_ned)  # type: ignore[assignment]
        self.quaternion = tuple(c / n for c in quaternion)  # type: ignore[assignment]
        self.rates_frd = tuple(float(c) for c in rates_frd)  # type: ignore[assignment]
        if rotor_thrust_n is not None:
            self.rotor_thrust_n = tuple(float(c) for c in rotor_thrust_n)  # type: ignore[assignment]
        self.on_ground = False

    @property
    def thrust_n(self) -> float:
        """Collective thrust (N) along body -z."""
        return sum(self.rotor_thrust_n)

    # ------------------------------------------------------------------ step
    def step(
        self,
        dt: float,
        motor_cmd: tuple[float, float, float, float],
        accel_disturbance_ned: tuple[float, float, float],
        wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Advance the truth state by ``dt`` s (one RK4 step).

        ``motor_cmd``: normalized rotor commands, clamped to [0, 1] (NaN counts as 0).
        ``accel_disturbance_ned``: acceleration (m/s^2, NED) added to the translational
        dynamics, held over the step.
        ``wind_ned``: the air's velocity (m/s, NED), held over the step; drag acts on
        v - wind. On the ground neither moves the vehicle.
        """
        if dt != self._lag_dt:
            self._lag_dt = dt
            self._lag_half = math.exp(-0.5 * dt / self._tau_m)
            self._lag_full = math.exp(-dt / self._tau_m)
        fmax = self._fmax
        c1, c2, c3, c4 = motor_cmd
        # read_motors: clamp; "not c > 0" also maps NaN to 0
        c1 = 0.0 if not c1 > 0.0 else (fmax if c1 >= 1.0 else c1 * fmax)
        c2 = 0.0 if not c2 > 0.0 else (fmax if c2 >= 1.0 else c2 * fmax)
        c3 = 0.0 if not c3 > 0.0 else (fmax if c3 >= 1.0 else c3 * fmax)
        c4 = 0.0 if not c4 > 0.0 else (fmax if c4 >= 1.0 else c4 * fmax)
        f1, f2, f3, f4 = self.rotor_thrust_n
        # generate_force_and_torques: each rotor is f(s) = c + (f0 - c) e^(-s/tau), and the
        # wrench is linear in the rotor thrusts, so W(s) = Wc + (W0 - Wc) e^(-s/tau) exactly.
        _, rx, ry, rz = self._rows
        Tc = c1 + c2 + c3 + c4
        Xc = rx[0] * c1 + rx[1] * c2 + rx[2] * c3 + rx[3] * c4
        Yc = ry[0] * c1 + ry[1] * c2 + ry[2] * c3 + ry[3] * c4
        Zc = rz[0] * c1 + rz[1] * c2 + rz[2] * c3 + rz[3] * c4
        dT = f1 + f2 + f3 + f4 - Tc
        dX = rx[0] * f1 + rx[1] * f2 + rx[2] * f3 + rx[3] * f4 - Xc
        dY = ry[0] * f1 + ry[1] * f2 + ry[2] * f3 + ry[3] * f4 - Yc
        dZ = rz[0] * f1 + rz[1] * f2 + rz[2] * f3 + rz[3] * f4 - Zc
        eh = self._lag_half
        ef = self._lag_full
        self.rotor_thrust_n = (
            c1 + (f1 - c1) * ef,
            c2 + (f2 - c2) * ef,
            c3 + (f3 - c3) * ef,
            c4 + (f4 - c4) * ef,
        )
        wx_d, wy_d, wz_d = accel_disturbance_ned
        px, py, pz = self.position_ned
        vx, vy, vz = self.velocity_ned
        qw, qx, qy, qz = self.quaternion
        ox, oy, oz = self.rates_frd
        # the right-hand side sees only the air-relative velocity (its drag); p' = v below
        nx, ny, nz = wind_ned
        ux, uy, uz = vx - nx, vy - ny, vz - nz

        if self.on_ground:
            # Sitting level on z = 0: lift off only once thrust beats weight (+ disturbance).
            T_end = Tc + dT * ef
            if G + wz_d - T_end / self._m >= 0.0:
                self.specific_force_frd = (0.0, 0.0, -G)
                return
            self.on_ground = False

        f = self._deriv
        T0, X0, Y0, Z0 = Tc + dT, Xc + dX, Yc + dY, Zc + dZ
        Th, Xh, Yh, Zh = Tc + dT * eh, Xc + dX * eh, Yc + dY * eh, Zc + dZ * eh
        Tf, Xf, Yf, Zf = Tc + dT * ef, Xc + dX * ef, Yc + dY * ef, Zc + dZ * ef
        h = 0.5 * dt
        k1 = f(ux, uy, uz, qw, qx, qy, qz, ox, oy, oz, T0, X0, Y0, Z0, wx_d, wy_d, wz_d)
        k2 = f(
            ux + h * k1[0], uy + h * k1[1], uz + h * k1[2],
            qw + h * k1[3], qx + h * k1[4], qy + h * k1[5], qz + h * k1[6],
            ox + h * k1[7], oy + h * k1[8], oz + h * k1[9],
            Th, Xh, Yh, Zh, wx_d, wy_d, wz_d,
        )  # fmt: skip
        k3 = f(
            ux + h * k2[0], uy + h * k2[1], uz + h * k2[2],
            qw + h * k2[3], qx + h * k2[4], qy + h * k2[5], qz + h * k2[6],
            ox + h * k2[7], oy + h * k2[8], oz + h * k2[9],
            Th, Xh, Yh, Zh, wx_d, wy_d, wz_d,
        )  # fmt: skip
        k4 = f(
            ux + dt * k3[0], uy + dt * k3[1], uz + dt * k3[2],
            qw + dt * k3[3], qx + dt * k3[4], qy + dt * k3[5], qz + dt * k3[6],
            ox + dt * k3[7], oy + dt * k3[8], oz + dt * k3[9],
            Tf, Xf, Yf, Zf, wx_d, wy_d, wz_d,
        )  # fmt: skip
        s = dt / 6.0
        # position: p' = v, so its RK4 increments are the velocity stages
        px += s * (6.0 * vx + dt * (k1[0] + k2[0] + k3[0]))
        py += s * (6.0 * vy + dt * (k1[1] + k2[1] + k3[1]))
        pz += s * (6.0 * vz + dt * (k1[2] + k2[2] + k3[2]))
        vx += s * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        vy += s * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        vz += s * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        qw += s * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        qx += s * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
        qy += s * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5])
        qz += s * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
        ox += s * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7])
        oy += s * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8])
        oz += s * (k1[9] + 2.0 * (k2[9] + k3[9]) + k4[9])
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw *= n
        qx *= n
        qy *= n
        qz *= n

        if pz > 0.0:
            # Touch-down: the ground stops the vehicle; it rests if thrust cannot hold it up.
            pz = 0.0
            if vz > 0.0:
                vz = 0.0
            if G + wz_d - Tf / self._m >= 0.0:
                self._rest(
                    px, py, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                )
                return
        self.position_ned = (px, py, pz)
        self.velocity_ned = (vx, vy, vz)
        self.quaternion = (qw, qx, qy, qz)
        self.rates_frd = (ox, oy, oz)
        # reconstruct_sensors_signals: specific force in body = (drag + thrust)/m + R^T w
        m = self._m
        bx, by, bz = _rotate_inv(qw, qx, qy, qz, vx - nx, vy - ny, vz - nz)
        sp = math.sqrt(bx * bx + by * by + bz * bz)
        (kx, ky, kz), (cx, cy, cz) = self._drag, self._quad
        ex, ey, ez = _rotate_inv(qw, qx, qy, qz, wx_d, wy_d, wz_d)
        self.specific_force_frd = (
            -(kx + cx * sp) * bx / m + ex,
            -(ky + cy * sp) * by / m + ey,
            (-(kz + cz * sp) * bz - Tf) / m + ez,
        )

    def _drag_frd(
        self, qw: float, qx: float, qy: float, qz: float, ux: float, uy: float, uz: float
    ) -> tuple[float, float, float]:
        """Drag force (N, body FRD) at attitude q for the air-relative velocity u (m/s NED)."""
        bx, by, bz = _rotate_inv(qw, qx, qy, qz, ux, uy, uz)
        speed = math.sqrt(bx * bx + by * by + bz * bz)
        (kx, ky, kz), (cx, cy, cz) = self._drag, self._quad
        return (
            -(kx + cx * speed) * bx,
            -(ky + cy * speed) * by,
            -(kz + cz * speed) * bz,
        )

    def drag_accel_ned(self, wind_ned: tuple[float, float, float]) -> tuple[float, float, float]:
        """Drag force per mass (m/s^2, NED) now, in the air velocity ``wind_ned`` (m/s, NED);
        zero on the ground, where the vehicle rests whatever the wind."""
        if self.on_ground:
            return (0.0, 0.0, 0.0)
        qw, qx, qy, qz = self.quaternion
        vx, vy, vz = self.velocity_ned
        nx, ny, nz = wind_ned
        fx, fy, fz = self._drag_frd(qw, qx, qy, qz, vx - nx, vy - ny, vz - nz)
        m = self._m
        ax, ay, az = _rotate(qw, qx, qy, qz, fx, fy, fz)
        return (ax / m, ay / m, az / m)

    def _rest(self, px: float, py: float, yaw: float) -> None:
        """Settle on the ground: level attitude keeping the heading ``yaw`` (rad), no motion."""
        qw, qz = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        self.position_ned = (px, py, 0.0)
        self.velocity_ned = (0.0, 0.0, 0.0)
        self.quaternion = (qw, 0.0, 0.0, qz)
        self.rates_frd = (0.0, 0.0, 0.0)
        self.on_ground = True
        self.specific_force_frd = (0.0, 0.0, -G)


def _make_deriv(
    mass: float,
    drag: tuple[float, float, float],
    quad: tuple[float, float, float],
    inertia: tuple[float, float, float],
) -> Callable[..., tuple[float, ...]]:
    """The right-hand side of the rigid-body equations with the vehicle's constants bound:
    linear drag ``drag`` (N per m/s) and quadratic drag ``quad`` (N per (m/s)^2) per body axis.

    A closure over precomputed locals: attribute look-ups in the 4 evaluations per step
    are a measurable share of the step's cost in pure Python.
    """
    kx, ky, kz = (-d / mass for d in drag)
    cx, cy, cz = (-c / mass for c in quad)
    sqrt = math.sqrt
    inv_m = 1.0 / mass
    ixx, iyy, izz = inertia
    ax_, ay_, az_ = (izz - iyy) / ixx, (ixx - izz) / iyy, (iyy - ixx) / izz
    bx_, by_, bz_ = 1.0 / ixx, 1.0 / iyy, 1.0 / izz

    def deriv(
        vx: float,
        vy: float,
        vz: float,
        qw: float,
        qx: float,
        qy: float,
        qz: float,
        ox: float,
        oy: float,
        oz: float,
        T: float,
        tx: float,
        ty: float,
        tz: float,
        wx: float,
        wy: float,
        wz: float,
    ) -> tuple[float, float, float, float, float, float, float, float, float, float]:
        """Time derivative of (v, q, omega) under thrust T (N) and torques (N m, FRD);
        (vx, vy, vz) is the velocity relative to the air (m/s NED), which only drag sees.

        v' = g e3 + R (drag_b - T e3) / m + w        (eq. 1b plus drag)
        q' = q (x) (0, omega) / 2                      (eq. 1c in quaternions)
        omega' = I^-1 (tau - omega x I omega)           (eq. 1d)
        """
        # rotation matrix body -> NED (q need not be exactly unit inside a stage)
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wxq, wyq, wzq = qw * qx, qw * qy, qw * qz
        r00 = 1.0 - 2.0 * (yy + zz)
        r01 = 2.0 * (xy - wzq)
        r02 = 2.0 * (xz + wyq)
        r10 = 2.0 * (xy + wzq)
        r11 = 1.0 - 2.0 * (xx + zz)
        r12 = 2.0 * (yz - wxq)
        r20 = 2.0 * (xz - wyq)
        r21 = 2.0 * (yz + wxq)
        r22 = 1.0 - 2.0 * (xx + yy)
        # body-frame force per mass: drag on the body airspeed b = R^T v, thrust along -z
        bx = r00 * vx + r10 * vy + r20 * vz
        by = r01 * vx + r11 * vy + r21 * vz
        bz = r02 * vx + r12 * vy + r22 * vz
        sp = sqrt(bx * bx + by * by + bz * bz)
        fbx = (kx + cx * sp) * bx
        fby = (ky + cy * sp) * by
        fbz = (kz + cz * sp) * bz - T * inv_m
        return (
            r00 * fbx + r01 * fby + r02 * fbz + wx,
            r10 * fbx + r11 * fby + r12 * fbz + wy,
            r20 * fbx + r21 * fby + r22 * fbz + G + wz,
            0.5 * (-qx * ox - qy * oy - qz * oz),
            0.5 * (qw * ox + qy * oz - qz * oy),
            0.5 * (qw * oy - qx * oz + qz * ox),
            0.5 * (qw * oz + qx * oy - qy * ox),
            tx * bx_ - ax_ * oy * oz,
            ty * by_ - ay_ * oz * ox,
            tz * bz_ - az_ * ox * oy,
        )  # fmt: skip

    return deriv


def _rotate(
    qw: float, qx: float, qy: float, qz: float, x: float, y: float, z: float
) -> tuple[float, float, float]:
    """R(q) (x, y, z): a body FRD vector expressed in NED (q unit, body -> NED)."""
    tx = 2.0 * (qy * z - qz * y)
    ty = 2.0 * (qz * x - qx * z)
    tz = 2.0 * (qx * y - qy * x)
    return (
        x + qw * tx + qy * tz - qz * ty,
        y + qw * ty + qz * tx - qx * tz,
        z + qw * tz + qx * ty - qy * tx,
    )


def _rotate_inv(
    qw: float, qx: float, qy: float, qz: float, x: float, y: float, z: float
) -> tuple[float, float, float]:
    """R(q)^T (x, y, z): a NED vector expressed in body FRD (q unit, body -> NED)."""
    # v' = v + 2 w (t) + 2 u x t with t = u x v, for the conjugate (w, -u)
    tx = 2.0 * (-qy * z + qz * y)
    ty = 2.0 * (-qz * x + qx * z)
    tz = 2.0 * (-qx * y + qy * x)
    return (
        x + qw * tx - qy * tz + qz * ty,
        y + qw * ty - qz * tx + qx * tz,
        z + qw * tz - qx * ty + qy * tx,
    )
