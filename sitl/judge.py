"""Judge a flight from the SITL's ground truth (and the commands the companion logged).

Independent of the companion's code on purpose: the true features come from the closed
forms for points on the ground (s1 = x_g^v/z*, s2 = y_g^v/z*, s3 = z/z*, s4 = psi* - psi),
not from the companion's image pipeline, so a bug there shows up here.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl.truthlog import read_truth_log

# The paper's bounds (docs/model.md section 8): |s| <= (1, 1, 4, 3.14), |v| <= 0.5, |h| <= 2,
# |psidot| <= 0.3.
S_MAX = (1.0, 1.0, 4.0, 3.14)
V_MAX = (0.5, 0.5, 0.5)
U_MAX = (2.0, 2.0, 2.0, 0.3)


@dataclass
class Verdict:
    """What the truth says about one flight (times in s of simulation time)."""

    servo_start_s: float | None
    servo_end_s: float | None
    converged: bool
    t_converge_s: float | None  # from servo start to convergence
    final_pose_error_m: float
    final_yaw_error_rad: float
    min_state_margin: float  # smallest (bound - |x_i|) over the servo window; < 0: crossed
    min_state_margin_by: dict[str, float] = field(default_factory=dict)
    min_input_margin: float = math.inf
    min_input_margin_by: dict[str, float] = field(default_factory=dict)
    target_always_in_view: bool = True
    min_edge_px: float = math.inf
    final_s_error: float = math.nan


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def true_features(
    truth: dict[str, np.ndarray],
    centroid: tuple[float, float, float],
    z_star: float,
    yaw_star: float,
) -> np.ndarray:
    """(T, 7) true x = (s, v^v) at every truth row."""
    yaw = truth["yaw"]
    c, s = np.cos(yaw), np.sin(yaw)
    dx = centroid[0] - truth["x"]
    dy = centroid[1] - truth["y"]
    height = centroid[2] - truth["z"]
    xg = c * dx + s * dy  # Rz(psi)^T (c - p), x component
    yg = -s * dx + c * dy
    vx = c * truth["vx"] + s * truth["vy"]
    vy = -s * truth["vx"] + c * truth["vy"]
    s4 = np.array([_wrap(yaw_star - y) for y in yaw])
    return np.column_stack([xg / z_star, yg / z_star, height / z_star, s4, vx, vy, truth["vz"]])


def judge(
    truth_path: str | Path,
    flight_log_path: str | Path | None,
    servo_window: tuple[float | None, float | None],
    t_converged: float | None,
    target_points: list[tuple[float, float, float]],
    z_star: float = 1.0,
    yaw_star: float = 0.0,
) -> Verdict:
    """Judge over ``servo_window`` (sim s); ``t_converged`` the companion's claim, checked."""
    cols = read_truth_log(truth_path)
    truth = {k: np.asarray(v) for k, v in cols.items()}
    t = truth["t"]
    start, end = servo_window
    lo = start if start is not None else t[0]
    hi = end if end is not None else t[-1]
    mask = (t >= lo) & (t <= hi)
    if not mask.any():
        mask = np.ones_like(t, dtype=bool)
    centroid = tuple(np.mean(np.asarray(target_points, dtype=float), axis=0))
    x = true_features(truth, centroid, z_star, yaw_star)[mask]
    bounds = np.array(S_MAX + V_MAX)
    margins = bounds - np.abs(x)
    names = ("s1", "s2", "s3", "s4", "vx", "vy", "vz")
    by = {n: float(margins[:, i].min()) for i, n in enumerate(names)}
    last = np.flatnonzero(mask)[-1]
    goal = np.array([centroid[0], centroid[1], centroid[2] - z_star])
    pos = np.array([truth["x"][last], truth["y"][last], truth["z"][last]])
    verdict = Verdict(
        servo_start_s=start,
        servo_end_s=end,
        converged=t_converged is not None,
        t_converge_s=None if t_converged is None or start is None else t_converged - start,
        final_pose_error_m=float(np.linalg.norm(pos - goal)),
        final_yaw_error_rad=abs(_wrap(float(truth["yaw"][last]) - yaw_star)),
        min_state_margin=min(by.values()),
        min_state_margin_by=by,
        target_always_in_view=bool(np.all(truth["points_in_image"][mask] >= 1)),
        min_edge_px=float(truth["min_edge_px"][mask].min()),
        final_s_error=float(np.linalg.norm(x[-1, :4] - np.array([0.0, 0.0, 1.0, 0.0]))),
    )
    if flight_log_path is not None and Path(flight_log_path).exists():
        with Path(flight_log_path).open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("u1")]
        if rows:
            u = np.array([[float(r[f"u{i}"]) for i in range(1, 5)] for r in rows])
            um = np.array(U_MAX) - np.abs(u)
            verdict.min_input_margin_by = {
                n: float(um[:, i].min()) for i, n in enumerate(("h1", "h2", "h3", "yaw_rate"))
            }
            verdict.min_input_margin = min(verdict.min_input_margin_by.values())
    return verdict
