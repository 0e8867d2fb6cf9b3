"""Rotor geometry of the quadrotor in X configuration and its force/torque map.

Body frame FRD (x forward, y right, z down). Each rotor pushes along body -z; a rotor
spinning counter-clockwise seen from above reacts on the body with a positive (FRD) yaw
torque. Rotor order and spin directions follow PX4's quad X: 1 front-right CCW, 2 rear-left
CCW, 3 front-left CW, 4 rear-right CW.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Rotor:
    """One rotor: position in body FRD (m) and spin (+1 CCW seen from above, -1 CW)."""

    x_m: float
    y_m: float
    spin: int


def quad_x(arm_length_m: float) -> tuple[Rotor, Rotor, Rotor, Rotor]:
    """The four rotors of a quad X with arms of ``arm_length_m`` at 45 deg, in PX4's order."""
    a = arm_length_m / math.sqrt(2.0)
    return (Rotor(a, a, 1), Rotor(-a, -a, 1), Rotor(a, -a, -1), Rotor(-a, a, -1))


def wrench_rows(
    rotors: tuple[Rotor, ...], torque_coeff_m: float
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """Rows mapping rotor thrusts f_i (N) to (T, tau_x, tau_y, tau_z) (N, N m, body FRD).

    T = sum f_i is the collective thrust along body -z; a thrust at (x, y, 0) pointing along
    -z gives the torque (x, y, 0) x (0, 0, -f) = (-y f, x f, 0); the yaw torque is the rotor
    drag reaction spin * k * f.
    """
    return (
        tuple(1.0 for _ in rotors),
        tuple(-r.y_m for r in rotors),
        tuple(r.x_m for r in rotors),
        tuple(r.spin * torque_coeff_m for r in rotors),
    )
