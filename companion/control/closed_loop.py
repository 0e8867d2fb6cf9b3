"""Closed loop of a controller and the numpy IBVS model with bounded disturbances (no SITL).

The "true" plant is ``dx/dt = f(x, u) + w(t)`` (eq. (7)) integrated with RK4 on a grid
``plant_substeps`` times finer than delta, ``u`` held over each interval. Disturbances are
bounded in the 2-norm by ``w_bar`` (units of dx/dt) and drawn from a seeded generator:

- ``random``: uniform in the ball, held for ``hold_s``;
- ``adversarial``: full magnitude, pushing the state component closest to its bound (distance
  measured in units of the tightening, ``sqrt(P^-1_ii)``) toward that bound.

Every fine step is checked against X, so a crossing between samples is not missed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from companion.control import visibility as vis
from companion.control.model import NU, NX, f_numpy

Disturbance = Callable[[float, np.ndarray], np.ndarray]

# The paper's printed s(0) at rest (docs/model.md section 3: pose (-1, -0.6, -3), yaw -0.174).
PAPER_S0 = np.array([0.881, 0.764, 3.0, 0.174, 0.0, 0.0, 0.0])


def random_ball(w_bar: float, seed: int, hold_s: float = 0.1) -> Disturbance:
    """w(t) uniform in the 2-norm ball of radius ``w_bar``, piecewise constant over ``hold_s``."""
    rng = np.random.default_rng(seed)
    state: dict[str, object] = {"until": -np.inf, "w": np.zeros(NX)}

    def w(t: float, x: np.ndarray) -> np.ndarray:
        if t >= state["until"] - 1e-12:  # type: ignore[operator]
            d = rng.normal(size=NX)
            d /= np.linalg.norm(d)
            state["w"] = w_bar * rng.uniform() ** (1.0 / NX) * d
            state["until"] = t + hold_s
        return state["w"]  # type: ignore[return-value]

    return w


def adversarial(
    w_bar: float, x_max: np.ndarray, scale: np.ndarray, seed: int = 0, mix: float = 0.2
) -> Disturbance:
    """w(t) of magnitude ``w_bar`` pushing the component nearest its bound (in ``scale``
    units, e.g. ``sqrt(diag(P^-1))``) toward that bound, blended with a seeded random unit
    direction of weight ``mix`` (0: purely deterministic) and renormalized to ``w_bar``."""
    rng = np.random.default_rng(seed)

    def w(t: float, x: np.ndarray) -> np.ndarray:
        room = (x_max - np.abs(x)) / scale
        i = int(np.argmin(room))
        push = np.zeros(NX)
        push[i] = 1.0 if x[i] >= 0 else -1.0
        r = rng.normal(size=NX)
        d = (1.0 - mix) * push + mix * r / np.linalg.norm(r)
        return w_bar * d / np.linalg.norm(d)

    return w


def no_disturbance(t: float, x: np.ndarray) -> np.ndarray:
    return np.zeros(NX)


@dataclass
class ClosedLoopRun:
    """Samples at t_k = k delta: ``x`` (M+1, 7), ``u`` (M, 4); ``max_x_excess`` the largest
    ``|x_i| - xmax_i`` over every fine plant step (<= 0: never left X); ``worst_px`` per
    interval the largest distance (px) of a target point outside the real image (negative:
    inside), when an image geometry was given."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    statuses: list[str]
    solve_times_s: np.ndarray
    iterations: np.ndarray
    used_fallback: np.ndarray
    max_x_excess: float
    worst_px: np.ndarray = field(default_factory=lambda: np.zeros(0))


def simulate(
    controller: Callable[[np.ndarray, float], object],
    x0: np.ndarray,
    *,
    steps: int,
    delta_s: float,
    z_star: float,
    x_max: np.ndarray,
    disturbance: Disturbance = no_disturbance,
    plant_substeps: int = 10,
    geometry: vis.ImageGeometry | None = None,
    sensor_px: tuple[int, int] | None = None,
    stop: Literal["never"] | Callable[[np.ndarray], bool] = "never",
) -> ClosedLoopRun:
    """Run ``steps`` intervals; ``controller(x, t)`` returns an object with ``u`` (4,) and
    optionally ``status``, ``solve_time_s``, ``iterations``, ``used_fallback``
    (a :class:`~companion.control.nmpc.SolveResult`)."""
    h = delta_s / plant_substeps
    xs = [np.asarray(x0, dtype=float).copy()]
    us: list[np.ndarray] = []
    statuses: list[str] = []
    times: list[float] = []
    iters: list[int] = []
    fallback: list[bool] = []
    worst: list[float] = []
    excess = float(np.max(np.abs(xs[0]) - x_max))
    x = xs[0].copy()
    t = 0.0
    for _ in range(steps):
        res = controller(x.copy(), t)
        u = np.asarray(res.u, dtype=float).reshape(NU)  # type: ignore[attr-defined]
        us.append(u)
        statuses.append(str(getattr(res, "status", "")))
        times.append(float(getattr(res, "solve_time_s", 0.0)))
        iters.append(int(getattr(res, "iterations", 0)))
        fallback.append(bool(getattr(res, "used_fallback", False)))
        worst_k = -np.inf
        for j in range(plant_substeps):
            tj = t + j * h
            wj = disturbance(tj, x)

            def rhs(xx: np.ndarray, uu: np.ndarray, wj: np.ndarray = wj) -> np.ndarray:
                return f_numpy(xx, uu, z_star) + wj

            if geometry is not None and sensor_px is not None:
                worst_k = max(
                    worst_k, vis.outside_px(vis.pixels(x, u, geometry, z_star), sensor_px)
                )
            k1 = rhs(x, u)
            k2 = rhs(x + h / 2 * k1, u)
            k3 = rhs(x + h / 2 * k2, u)
            k4 = rhs(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            excess = max(excess, float(np.max(np.abs(x) - x_max)))
        worst.append(worst_k)
        t += delta_s
        xs.append(x.copy())
        if stop != "never" and stop(x):
            break
    return ClosedLoopRun(
        t=delta_s * np.arange(len(xs)),
        x=np.array(xs),
        u=np.array(us),
        statuses=statuses,
        solve_times_s=np.array(times),
        iterations=np.array(iters),
        used_fallback=np.array(fallback),
        max_x_excess=excess,
        worst_px=np.array(worst) if geometry is not None else np.zeros(0),
    )
