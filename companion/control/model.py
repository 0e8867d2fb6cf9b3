"""The IBVS model f(x, u) of docs/model.md section 4, written once for numpy and CasADi.

State ``x = (s1, s2, s3, s4, vx, vy, vz)``: image moments of the virtual camera plane
(dimensionless) and the velocity in the virtual camera frame V (m/s). Input
``u = (h1, h2, h3, psidot)``: ``h`` in V (m/s^2, ``h = g e3 - R_VC e3 T/m``) and the yaw rate
(rad/s). ``z_star`` is the desired height z* (m).

:func:`ibvs_rhs_terms` uses only ``+ - * /`` on the entries of ``x`` and ``u``, so the same code
evaluates on floats, numpy arrays (one column per sample) and CasADi SX/MX symbols; the stacked
forms :func:`f_numpy` and :func:`f_casadi` differ only in how they stack the seven terms.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

NX = 7
NU = 4
G = 9.8  # m/s^2, docs/model.md section 1

X_REF = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
U_REF = np.zeros(NU)


def ibvs_rhs_terms(x: Sequence[Any], u: Sequence[Any], z_star: float) -> list[Any]:
    """The seven entries of dx/dt = f(x, u) (eqs. (4)-(6)); units per second of each state."""
    s1, s2, _s3, _s4, vx, vy, vz = (x[i] for i in range(NX))
    h1, h2, h3, psidot = (u[i] for i in range(NU))
    return [
        -vx / z_star + s2 * psidot,
        -vy / z_star - s1 * psidot,
        -vz / z_star,
        -psidot,
        psidot * vy + h1,
        -psidot * vx + h2,
        h3,
    ]


def f_numpy(x: np.ndarray, u: np.ndarray, z_star: float) -> np.ndarray:
    """f(x, u) on numpy: ``x`` (7,) or (7, n), ``u`` (4,) or (4, n); returns the same shape as x."""
    x, u = np.asarray(x), np.asarray(u)
    if x.ndim == 1 and u.ndim == 1:
        # One state: on Python floats, 2 us against 15 for broadcasting numpy scalars (the
        # servo's prediction runs the RK4 on it every tick, on the latency's path).
        return np.array(ibvs_rhs_terms(x.tolist(), u.tolist(), z_star))
    return np.stack(np.broadcast_arrays(*ibvs_rhs_terms(x, u, z_star)))


def f_casadi(x: Any, u: Any, z_star: float) -> Any:
    """f(x, u) on CasADi symbols (SX or MX column vectors of 7 and 4 entries)."""
    return ca.vertcat(*ibvs_rhs_terms([x[i] for i in range(NX)], [u[i] for i in range(NU)], z_star))


def rk4(f: Callable[[Any, Any], Any], x: Any, u: Any, dt: float, substeps: int = 1) -> Any:
    """``substeps`` classic RK4 steps of length ``dt/substeps`` with ``u`` held (zero-order hold).

    Works on numpy arrays and CasADi symbols alike (only ``+`` and ``*`` are used).
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + (h / 2) * k1, u)
        k3 = f(x + (h / 2) * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def casadi_functions(z_star: float, dt: float, substeps: int) -> dict[str, ca.Function]:
    """CasADi Functions of the model: ``f(x,u)``, ``F(x,u)`` (one sampling interval) and the
    Jacobians ``A(x,u) = df/dx``, ``B(x,u) = df/du``."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    fx = f_casadi(x, u, z_star)
    step = rk4(lambda xx, uu: f_casadi(xx, uu, z_star), x, u, dt, substeps)
    return {
        "f": ca.Function("f", [x, u], [fx], ["x", "u"], ["xdot"]),
        "F": ca.Function("F", [x, u], [step], ["x", "u"], ["x_next"]),
        "A": ca.Function("A", [x, u], [ca.jacobian(fx, x)], ["x", "u"], ["A"]),
        "B": ca.Function("B", [x, u], [ca.jacobian(fx, u)], ["x", "u"], ["B"]),
    }


def step_numpy(x: np.ndarray, u: np.ndarray, z_star: float, dt: float, substeps: int) -> np.ndarray:
    """One sampling interval of the nominal model on numpy (RK4, ``u`` held); x in, x out."""
    return rk4(lambda xx, uu: f_numpy(xx, uu, z_star), x, u, dt, substeps)
