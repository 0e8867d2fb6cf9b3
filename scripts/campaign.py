"""Reliability campaign (issue 7): many randomised flights of the real SITL and companion.

``scripts/campaign.py --flights N --seed S [--jobs J] [--out DIR]`` draws every flight from
the seed (initial pose, disturbance, sensor noise, camera latency and drops, faults), flies J
at a time through ``scripts/flightlib.py`` (one SITL and one companion process per flight, on
their own ``--instance`` ports, killed at a per-flight wall-clock limit), judges each flight
from the SITL's truth log and the companion's flight logs, and writes ``DIR/report.md``,
``DIR/report.json`` and PNG plots. ``--only K`` replays flight K of seed S alone.

The last line printed is one JSON object: flights, passed, violations, hangs,
t_converge_s_median, t_converge_s_p95 (and a few more keys).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import random
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from flightlib import (
    BASE_PORTS,
    PAPER_TARGET,
    PROFILE,
    ROOT,
    FlightControl,
    FlightResult,
    _port_free,
    fly,
    transition_time,
)
from pymavlink.dialects.v20 import common as mavlink

from sitl.camera.pinhole import intrinsics, project_points, quaternion_from_euler
from sitl.config import load_sitl_config
from sitl.judge import U_MAX
from sitl.truthlog import read_truth_log

SPEED = 2.0  # the integration tests' speed: faster lets the companion's wall time eat sim time
V_TOL = 0.0  # m/s over the 0.5 bound: none, as tests/flightcheck.py
U_TOL = 1e-6  # IPOPT/qpOASES relax bounds by about 2e-8
POSE_TOL_M = 0.10
HOLD_MODE = 50593792  # PX4 AUTO_LOITER custom_mode
OFFBOARD_MODE = 393216
HANDING_BACK = ("finishing", "aborting", "stopping", "done")
# A resumed or restarted companion: servoing again, or searching for a target its fault hid.
RESUMED = frozenset({"servoing", "searching"})
FAULT_KINDS = ("target_hidden", "link_cut", "companion_killed", "gcs_takeover")
FAULT_PROBABILITY = {
    "target_hidden": 0.25,
    "link_cut": 0.25,
    "companion_killed": 0.2,
    "gcs_takeover": 0.12,
}
DISTURBANCE_TYPES = ("none", "constant", "bounded_random", "gust")


# ------------------------------------------------------------------------------------ draw


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind`` from FAULT_KINDS, ``after_s`` sim seconds after the
    companion (re)enters servoing, ``duration_s`` (hidden/cut time, or the restart delay)."""

    kind: str
    after_s: float
    duration_s: float


@dataclass(frozen=True)
class FlightDraw:
    """Everything one flight varies, drawn from (seed, index) alone so it can be replayed.

    ``position_m`` NED (m) of the vehicle hovering level at ``yaw_rad``; ``s0`` the true
    features there (V frame, z* = 1 m); ``disturbance`` the SITL's DisturbanceConfig mapping
    (accelerations in m/s^2 NED); ``magnitude_m_s2`` its 2-norm bound; ``above_w_bar`` marks
    flights drawn beyond the design's w_bar."""

    seed: int
    index: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    s0: tuple[float, float, float, float]
    min_edge_px: float
    disturbance: dict[str, Any]
    magnitude_m_s2: float
    above_w_bar: bool
    sensor_noise: dict[str, float]
    latency_s: float
    drop_probability: float
    faults: tuple[Fault, ...] = ()


@dataclass(frozen=True)
class DrawLimits:
    """The region flights start in and what they may be subjected to, from the profile."""

    s_max: tuple[float, float, float, float]
    z_star_m: float
    w_bar: float
    t_abort_s: float
    offboard_loss_s: float = 1.0  # the SITL's COM_OF_LOSS_T
    edge_min_px: float = 20.0  # the NMPC's visibility margin (10 px binned) plus slack
    s_inset: float = 0.1  # start this far inside |s1|, |s2| <= 1
    height_m: tuple[float, float] = (1.5, 3.8)
    yaw_max_rad: float = 0.8
    above_fraction: float = 0.15
    above_factor: tuple[float, float] = (1.5, 4.0)


def limits_from_profile(profile: Path, **overrides: Any) -> DrawLimits:
    """Bounds (s_max, z*, w_bar, t_abort_s) read from the companion's sections of ``profile``."""
    doc = yaml.safe_load(profile.read_text())
    return DrawLimits(
        s_max=tuple(float(v) for v in doc["control"]["bounds"]["s_max"]),
        z_star_m=float(doc["desired"]["height_m"]),
        w_bar=float(doc["control"]["w_bar"]),
        t_abort_s=float(doc.get("supervisor", {}).get("t_abort_s", 5.0)),
        offboard_loss_s=float(doc["sitl"].get("params", {}).get("COM_OF_LOSS_T", 1.0)),
        **overrides,
    )


def edge_distance_px(pixels: np.ndarray, width: int, height: int) -> float:
    """Smallest distance (binned px) of any projected point to the image border."""
    if not np.all(np.isfinite(pixels)):
        return -math.inf
    col, row = pixels[:, 0], pixels[:, 1]
    d = np.minimum.reduce([col + 0.5, width - 0.5 - col, row + 0.5, height - 0.5 - row])
    return float(d.min())


def draw_pose(
    rng: random.Random, lim: DrawLimits, camera: Any
) -> tuple[tuple[float, float, float], float, tuple[float, float, float, float], float]:
    """A hovering pose with s inside X and the whole target in the image (rejection sampling).

    Returns (position NED m, yaw rad, s0 = (s1, s2, s3, s4), smallest edge distance px)."""
    centroid = np.mean(np.asarray(PAPER_TARGET, dtype=float), axis=0)
    _, _, _, width, height = intrinsics(camera)
    smax = min(lim.s_max[0], lim.s_max[1]) - lim.s_inset
    hi = min(lim.height_m[1], lim.s_max[2] * lim.z_star_m - lim.s_inset)
    yaw_max = min(lim.yaw_max_rad, lim.s_max[3])
    for _ in range(10_000):
        s1, s2 = rng.uniform(-smax, smax), rng.uniform(-smax, smax)
        h = rng.uniform(lim.height_m[0], hi)
        yaw = rng.uniform(-yaw_max, yaw_max)
        c, s = math.cos(yaw), math.sin(yaw)
        xg, yg = s1 * lim.z_star_m, s2 * lim.z_star_m
        # x_g^v = Rz(yaw)^T (c - p): so p = c - Rz(yaw) (xg, yg)
        pos = (
            float(centroid[0] - (c * xg - s * yg)),
            float(centroid[1] - (s * xg + c * yg)),
            float(centroid[2] - h),
        )
        q = quaternion_from_euler(0.0, 0.0, yaw)
        pixels, _ = project_points(np.asarray(PAPER_TARGET), pos, q, camera)
        edge = edge_distance_px(pixels, width, height)
        if edge >= lim.edge_min_px:
            s0 = (s1, s2, h / lim.z_star_m, -yaw)  # s4 = psi* - psi with psi* = 0
            return pos, yaw, s0, edge
    raise RuntimeError("no initial pose satisfies the limits")


def draw_disturbance(rng: random.Random, lim: DrawLimits) -> tuple[dict[str, Any], float, bool]:
    """A SITL disturbance mapping, its 2-norm bound (m/s^2) and whether it exceeds w_bar."""
    above = rng.random() < lim.above_fraction
    kind = rng.choice(DISTURBANCE_TYPES[1:]) if above else rng.choice(DISTURBANCE_TYPES)
    if above:
        mag = lim.w_bar * rng.uniform(*lim.above_factor)
    else:
        mag = lim.w_bar * rng.uniform(0.2, 1.0)
    seed = rng.randrange(1_000_000)
    if kind == "none":
        return {"type": "none"}, 0.0, False
    if kind == "bounded_random":
        process = rng.choice(("piecewise_constant", "gauss_markov"))
        d = {"type": kind, "w_bar": round(mag, 6), "process": process, "seed": seed}
        d["hold_s" if process == "piecewise_constant" else "tau_s"] = round(rng.uniform(0.2, 2), 3)
        return d, mag, above
    direction = np.array([rng.gauss(0, 1) for _ in range(3)])
    vec = [round(float(v), 6) for v in direction / np.linalg.norm(direction) * mag]
    if kind == "constant":
        return {"type": kind, "constant_m_s2": vec, "seed": seed}, mag, above
    period = round(rng.uniform(1.0, 6.0), 3)
    return (
        {"type": kind, "gust_amplitude_m_s2": vec, "gust_period_s": period, "seed": seed},
        (mag),
        above,
    )


def draw_faults(rng: random.Random) -> tuple[Fault, ...]:
    """Each fault with its probability, in a fixed order (a GCS takeover always last)."""
    faults = []
    for kind in FAULT_KINDS:
        if rng.random() < FAULT_PROBABILITY[kind]:
            after = round(rng.uniform(0.5, 2.0), 3)
            dur = round(rng.uniform(1.0, 3.0), 3) if kind != "gcs_takeover" else 0.0
            if kind == "companion_killed":
                dur = round(rng.uniform(1.5, 3.0), 3)  # restart delay: past COM_OF_LOSS_T
            faults.append(Fault(kind, after, dur))
    return tuple(faults)


def draw_flight(seed: int, index: int, lim: DrawLimits, camera: Any) -> FlightDraw:
    """Flight ``index`` of the campaign with ``seed``: independent of every other index."""
    rng = random.Random(f"campaign:{seed}:{index}")
    pos, yaw, s0, edge = draw_pose(rng, lim, camera)
    dist, mag, above = draw_disturbance(rng, lim)
    noise = {
        "velocity_m_s": round(rng.uniform(0.0, 0.02), 5),
        "position_m": round(rng.uniform(0.0, 0.01), 5),
        "attitude_rad": round(rng.uniform(0.0, 0.002), 6),
        "rate_rad_s": round(rng.uniform(0.0, 0.005), 6),
        "seed": rng.randrange(1_000_000),
    }
    return FlightDraw(
        seed=seed,
        index=index,
        position_m=tuple(round(v, 5) for v in pos),
        yaw_rad=round(yaw, 5),
        s0=tuple(round(v, 5) for v in s0),
        min_edge_px=round(edge, 2),
        disturbance=dist,
        magnitude_m_s2=round(mag, 6),
        above_w_bar=above,
        sensor_noise=noise,
        latency_s=round(rng.uniform(0.0, 0.08), 4),
        drop_probability=round(rng.uniform(0.0, 0.3), 4),
        faults=draw_faults(rng),
    )


def sitl_args(draw: FlightDraw) -> tuple[str, ...]:
    """The SITL's ``--set`` overrides that realise ``draw`` on the paper scenario."""
    sets = {
        "scenarios.paper.position_m": list(draw.position_m),
        "scenarios.paper.yaw_rad": draw.yaw_rad,
        "scenarios.paper.disturbance": draw.disturbance,
        "sensor_noise": draw.sensor_noise,
        "camera.latency_s": draw.latency_s,
        "camera.drop_probability": draw.drop_probability,
        "camera.seed": draw.seed * 1000 + draw.index,
    }
    args: list[str] = []
    for key, value in sets.items():
        # YAML, not JSON: YAML 1.1 reads "6e-05" (no dot) as a string, PyYAML writes 6.0e-05
        text = yaml.safe_dump(value, default_flow_style=True, width=10_000)
        args += ["--set", f"{key}={text.removesuffix(chr(10)).removesuffix('...').strip()}"]
    return tuple(args)


def replay_command(draw: FlightDraw, out: Path) -> str:
    return (
        f"PYTHONPATH=. .venv/bin/python scripts/campaign.py --seed {draw.seed} "
        f"--only {draw.index} --out {out / f'replay{draw.index:04d}'}"
    )


# ------------------------------------------------------------------------- fault injection


def _last_transition(lines: list[str]) -> str | None:
    for line in reversed(lines):
        if "supervisor: " in line and " -> " in line:
            return line.split(" -> ", 1)[1].split(" ", 1)[0]
    return None


def _wait_servoing(ctl: FlightControl, deadline: float) -> bool:
    """Until the running companion's latest supervisor state is servoing; False if it
    exited or the flight's deadline passed."""
    while time.monotonic() < deadline:
        comp = ctl.companion
        assert comp is not None
        if _last_transition(comp.lines) == "servoing":
            return True
        if comp.proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def fault_hook(draw: FlightDraw, record: dict[str, Any], deadline: float, speed: float):
    """The ``during`` hook of ``fly``: injects ``draw.faults`` in order, each ``after_s`` sim
    seconds into a servo phase; writes what it did (wall times) into ``record``."""

    def during(ctl: FlightControl) -> None:
        record["injected"] = []
        for fault in draw.faults:
            if not _wait_servoing(ctl, deadline):
                record.setdefault("skipped", []).append(fault.kind)
                continue
            time.sleep(fault.after_s / speed)
            comp = ctl.companion
            assert comp is not None
            if comp.proc.poll() is not None or _last_transition(comp.lines) != "servoing":
                record.setdefault("skipped", []).append(fault.kind)
                continue
            entry = {"kind": fault.kind, "run": ctl.runs}
            if fault.kind == "target_hidden":
                ctl.sitl_command(mavlink.MAV_CMD_USER_1, 1, component=100)
                time.sleep(fault.duration_s / speed)
                ctl.sitl_command(mavlink.MAV_CMD_USER_1, 0, component=100)
            elif fault.kind == "link_cut":
                ctl.sitl_command(mavlink.MAV_CMD_USER_2, fault.duration_s)
                time.sleep(fault.duration_s / speed)
            elif fault.kind == "companion_killed":
                ctl.kill_companion()
                time.sleep(fault.duration_s / speed)
                ctl.start_companion()
            elif fault.kind == "gcs_takeover":
                ctl.sitl_command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3, 0)  # POSCTL
            record["injected"].append(entry)

    return during


# ---------------------------------------------------------------------------------- judging


def read_flight_log(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def states_of(rows: list[dict[str, str]]) -> list[str]:
    """The run's supervisor states in order, consecutive repeats dropped."""
    seq: list[str] = []
    for r in rows:
        if r.get("state") and (not seq or seq[-1] != r["state"]):
            seq.append(r["state"])
    return seq


def failsafe_mask(
    truth: dict[str, np.ndarray],
    state_t: np.ndarray,
    states: list[str],
    lo: float,
    hi: float,
    loss_s: float,
) -> np.ndarray:
    """Truth rows (bool) inside a failsafe window: from ``loss_s`` (COM_OF_LOSS_T) before the
    autopilot left OFFBOARD inside [lo, hi] sim s until the companion is servoing again, in
    OFFBOARD, with the whole target in view. The companion does not command there: the
    autopilot flies its last setpoint, then its own failsafe (or the pilot)."""
    t, mode = truth["t"], truth["custom_mode"]
    idx = np.clip(np.searchsorted(state_t, t, side="right") - 1, 0, len(states) - 1)
    servo = np.array([states[i] == "servoing" for i in idx]) & (t >= state_t[0])
    back = servo & (mode == OFFBOARD_MODE) & (truth["points_in_image"] >= 1)
    out = np.zeros_like(t, dtype=bool)
    left = np.flatnonzero((mode[:-1] == OFFBOARD_MODE) & (mode[1:] != OFFBOARD_MODE)) + 1
    for i in left:
        if not lo <= t[i] <= hi or states[idx[i]] in HANDING_BACK:
            continue  # the companion's own hand-back: it still answers for the vehicle
        later = np.flatnonzero(back & (t > t[i]))
        stop = t[later[0]] if len(later) else math.inf
        # Into HOLD: setpoints stopped arriving loss_s earlier. Anything else: the pilot.
        start = t[i] - loss_s - 0.1 if mode[i] == HOLD_MODE else t[i]
        out |= (t >= start) & (t < stop)
    return out


def _margins(x: np.ndarray, lim: DrawLimits, starts: np.ndarray | None = None) -> dict[str, float]:
    """Smallest bound - |x_i| per component over the rows ``x``; with ``starts`` (row indices
    where a commanded stretch begins) a component already outside at a start is judged as
    :func:`excuse_the_return` says."""
    names = ("s1", "s2", "s3", "s4", "vx", "vy", "vz")
    if not len(x):
        return dict.fromkeys(names, math.inf)
    margins = np.array((*lim.s_max, 0.5, 0.5, 0.5)) - np.abs(x)
    if starts is not None:
        margins = excuse_the_return(margins, starts)
    return {n: float(margins[:, i].min()) for i, n in enumerate(names)}


def excuse_the_return(margins: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``margins`` (rows, components: bound - |x|) with each component that is outside its
    bound at the first row of a commanded stretch (``starts``: its row indices, ascending)
    judged against where it was there, ``|x_start| - |x|``, until it is first back inside:
    the autopilot's failsafe flew it out while the companion was cut off, and a companion
    that takes it back answers for going no further out, not for where it found it."""
    out = np.array(margins, dtype=float)
    ends = [*starts[1:], len(out)]
    for a, b in zip(starts, ends, strict=True):
        for i in np.flatnonzero(out[a] < 0):
            back = np.flatnonzero(margins[a:b, i] >= 0)
            stop = a + (back[0] if len(back) else b - a)
            out[a:stop, i] = margins[a:stop, i] - margins[a, i]
    return out


def _true_margins(truth: dict[str, np.ndarray], lo: float, hi: float, lim: DrawLimits):
    """Smallest bound - |x_i| (s1..s4, vx..vz) over [lo, hi] sim s, from the truth only."""
    t = truth["t"]
    mask = (t >= lo) & (t <= hi)
    if not mask.any():
        mask = np.ones_like(t, dtype=bool)
    full = mask
    controlled = mask & ~truth["failsafe"]
    centroid = np.mean(np.asarray(PAPER_TARGET, dtype=float), axis=0)
    yaw = truth["yaw"][mask]
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = centroid[0] - truth["x"][mask], centroid[1] - truth["y"][mask]
    x = np.column_stack(
        [
            (c * dx + s * dy) / lim.z_star_m,
            (-s * dx + c * dy) / lim.z_star_m,
            (centroid[2] - truth["z"][mask]) / lim.z_star_m,
            (-yaw + math.pi) % (2 * math.pi) - math.pi,
            c * truth["vx"][mask] + s * truth["vy"][mask],
            -s * truth["vx"][mask] + c * truth["vy"][mask],
            truth["vz"][mask],
        ]
    )
    ctl = controlled[full]
    starts = np.flatnonzero((ctl & ~np.r_[False, ctl[:-1]])[ctl])  # in x[ctl]'s rows
    by, by_fs = _margins(x[ctl], lim, starts), _margins(x[~ctl], lim)
    view = bool(np.all(truth["points_in_image"][controlled] >= 1))
    edge = float(truth["min_edge_px"][controlled].min()) if controlled.any() else math.inf
    return by, by_fs, view, edge, full


def _fault_handled(
    fault: str,
    runs: list[list[str]],
    truth: dict[str, np.ndarray],
    kill_t: float | None,
    t_abort_s: float,
    duration_s: float,
    last_transitions: list[str],
) -> bool:
    """Whether the failsafe the daemon issue specifies for ``fault`` fired (and then what).

    ``runs``: each companion run's states as its flight log has them (the states ticks were
    logged in); ``last_transitions``: every state the last run's supervisor entered."""
    seq = [s for run in runs for s in run]
    if fault == "target_hidden":
        if "target_lost" not in seq:
            return False
        after = seq[seq.index("target_lost") + 1 :]
        if duration_s > t_abort_s:
            return "aborting" in after
        return "servoing" in after and "aborting" not in after
    if fault == "link_cut":
        if "link_lost" not in seq:
            return False
        after = seq[seq.index("link_lost") + 1 :]
        return bool(after) and after[0] == "priming" and bool(RESUMED & set(after))
    if fault == "companion_killed":
        if kill_t is None or len(runs) < 2:
            return False
        t, mode = truth["t"], truth["custom_mode"]
        # kill_t is the killed run's last flushed tick, up to ~1 s (10 rows) before the kill
        held = bool(np.any((t > kill_t) & (t < kill_t + 5.0) & (mode == HOLD_MODE)))
        return held and bool(RESUMED & set(runs[-1]))
    if fault == "gcs_takeover":
        # The supervisor's own transitions: a pilot who takes over between two ticks (while
        # the companion is handing back after converging) leaves no tick in the flight log.
        if "pilot_took_over" not in last_transitions:
            return False
        after = last_transitions[last_transitions.index("pilot_took_over") + 1 :]
        return after == ["done"]
    raise ValueError(fault)


def _dt(truth: dict[str, np.ndarray]) -> float:
    return float(np.median(np.diff(truth["t"]))) if len(truth["t"]) > 1 else 0.0


def judge_flight(res: Any, draw: FlightDraw, record: dict[str, Any], lim: DrawLimits) -> dict:
    """One flight's outcome from the SITL truth log and every companion run's flight log."""
    out: dict[str, Any] = {"index": draw.index, "above_w_bar": draw.above_w_bar}
    out["hung"] = bool(res.hung)
    out["notes"] = list(res.notes)
    run_dirs = [
        res.out_dir,
        *sorted((p for p in res.out_dir.glob("run*") if p.is_dir()), key=lambda p: int(p.name[3:])),
    ]
    logs = [read_flight_log(d / "flight.csv") for d in run_dirs]
    runs = [states_of(rows) for rows in logs]
    out["states"] = runs
    servo_t = [float(r["t"]) for rows in logs for r in rows if r.get("state") == "servoing"]
    summary = res.companion
    start = min(servo_t) if servo_t else None
    end = transition_time(summary, "finishing") or transition_time(summary, "done", last=True)
    if end is None and logs and logs[-1]:
        end = float(logs[-1][-1]["t"])
    conv = transition_time(summary, "converged")
    truth_path = res.out_dir / "truth.csv"
    truth = {}
    if truth_path.exists():
        truth = {k: np.asarray(v) for k, v in read_truth_log(truth_path).items()}
    if truth and np.any(truth["custom_mode"] == OFFBOARD_MODE):
        # A killed run's log loses its last unflushed second: OFFBOARD in the truth marks
        # the first servo start (the companion servoes once OFFBOARD is active) regardless.
        first = float(truth["t"][truth["custom_mode"] == OFFBOARD_MODE][0])
        start = first if start is None else min(start, first)
    if not truth or start is None:
        out.update(error="no truth log or never servoed", passed=False, violation=True)
        out["outcome"] = "error"
        return out
    hi = end or float(truth["t"][-1])
    offboard = truth["t"][truth["custom_mode"] == OFFBOARD_MODE]
    if len(offboard) and offboard[-1] >= start:
        # Out of OFFBOARD for good (a hand-back the autopilot took, or its failsafe): from
        # there the autopilot's hold flies the vehicle (a LOITER on its drifting estimate).
        hi = min(hi, float(offboard[-1]))
    # Every run's states as one step function of sim time; a killed run is "dead" after it.
    steps: list[tuple[float, str]] = []
    for rows in logs:
        steps += [(float(r["t"]), r["state"]) for r in rows if r.get("state")]
        if rows:
            steps.append((float(rows[-1]["t"]) + 0.15, "dead"))
    steps.sort()
    state_t = np.array([t for t, _ in steps])
    truth["failsafe"] = failsafe_mask(
        truth, state_t, [st for _, st in steps], start, hi, lim.offboard_loss_s
    )
    by, by_fs, view, edge, mask = _true_margins(truth, start, hi, lim)
    last = np.flatnonzero(mask)[-1]
    goal = np.mean(np.asarray(PAPER_TARGET, dtype=float), axis=0) - (0, 0, lim.z_star_m)
    pos = np.array([truth["x"][last], truth["y"][last], truth["z"][last]])
    yaw_err = abs((float(truth["yaw"][last]) + math.pi) % (2 * math.pi) - math.pi)
    u_rows = [r for rows in logs for r in rows if r.get("u1")]
    u = np.array([[float(r[f"u{i}"]) for i in range(1, 5)] for r in u_rows]).reshape(-1, 4)
    u_by = {
        n: float((U_MAX[i] - np.abs(u[:, i])).min()) if len(u) else math.inf
        for i, n in enumerate(("h1", "h2", "h3", "yaw_rate"))
    }
    solve = np.array([float(r["solve_ms"]) for rows in logs for r in rows if r.get("solve_ms")])
    kill_t = None
    if len(logs) > 1 and logs[0]:
        kill_t = float(logs[0][-1]["t"])  # the killed run's last logged tick
    faults = []
    durations = {f.kind: f.duration_s for f in draw.faults}
    transitions = [tr["to"] for tr in (summary or {}).get("transitions", [])]
    for entry in record.get("injected", []):
        kind = entry["kind"]
        ok = _fault_handled(kind, runs, truth, kill_t, lim.t_abort_s, durations[kind], transitions)
        faults.append({"kind": kind, "handled": ok})
    took_over = any(f["kind"] == "gcs_takeover" for f in faults)
    s_ok = all(by[n] >= 0.0 for n in ("s1", "s2", "s3", "s4"))
    v_ok = all(by[n] >= -V_TOL for n in ("vx", "vy", "vz"))
    u_ok = all(m >= -U_TOL for m in u_by.values())
    crossed = [n for n in ("s1", "s2", "s3", "s4") if by[n] < 0.0]
    crossed += [n for n in ("vx", "vy", "vz") if by[n] < -V_TOL]
    crossed += [n for n, m in u_by.items() if m < -U_TOL] + ([] if view else ["view"])
    violation = not (s_ok and v_ok and u_ok and view)
    converged = conv is not None
    pose_err = float(np.linalg.norm(pos - goal))
    out.update(
        converged=converged,
        t_converge_s=None if conv is None else round(conv - start, 3),
        final_pose_error_m=round(pose_err, 4),
        final_yaw_error_rad=round(yaw_err, 4),
        state_margin_by={k: round(v, 5) for k, v in by.items()},
        input_margin_by={k: round(v, 6) for k, v in u_by.items()},
        min_s_margin=round(min(by[n] for n in ("s1", "s2", "s3", "s4")), 5),
        min_v_margin=round(min(by[n] for n in ("vx", "vy", "vz")), 5),
        min_input_margin=round(min(u_by.values()), 6),
        failsafe_s=round(float(np.count_nonzero(truth["failsafe"] & mask)) * _dt(truth), 2),
        failsafe_margin_by={k: round(v, 5) for k, v in by_fs.items()},
        target_always_in_view=view,
        min_edge_px=round(edge, 2),
        violation=violation,
        crossed=crossed,
        faults=faults,
        faults_skipped=record.get("skipped", []),
        solve_ms={
            "n": len(solve),
            "median": round(float(np.median(solve)), 3) if len(solve) else None,
            "p99": round(float(np.percentile(solve, 99)), 3) if len(solve) else None,
            "max": round(float(solve.max()), 3) if len(solve) else None,
        },
        companion_runs=len(run_dirs),
    )
    goal_ok = (converged and pose_err < POSE_TOL_M) if not took_over else True
    # A fault left the vehicle uncommanded (its last setpoint, then the autopilot's hold) until
    # the target was out of the camera's view, and the companion never saw it again: its
    # target-lost failsafe (hold, hand back after t_abort) is what the daemon issue specifies,
    # and converging was out of its reach (it does not search). Counted apart from converged.
    out["lost_to_fault"] = bool(
        faults
        and not converged
        and all(f["handled"] for f in faults)
        and truth["failsafe"][last]
        and np.any(truth["failsafe"] & mask & (truth["points_in_image"] < 1))
        and "aborting" in runs[-1]
    )
    out["outcome"] = (
        "hung"
        if res.hung
        else "violation"
        if violation
        else "fault_unhandled"
        if not all(f["handled"] for f in faults)
        else "handled"
        if took_over
        else "lost_to_fault"
        if out["lost_to_fault"]
        else "converged"
        if goal_ok
        else "not_converged"
    )
    out["passed"] = out["outcome"] in ("converged", "handled", "lost_to_fault")
    return out


# ------------------------------------------------------------------------------ the runner


class InstancePool:
    """--instance numbers for parallel flights: never two of ours on the same ports (instances
    40 or 100 apart share one: 14540+n / 14580+n, 5600+n / 5700+n)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._used: set[int] = set()
        self._rng = random.Random()

    def take(self) -> int:
        with self._lock:
            for _ in range(500):
                n = self._rng.randint(20, 190)
                ports = {b + n for b in BASE_PORTS}
                taken = {b + m for b in BASE_PORTS for m in self._used}
                if not ports & taken and all(_port_free(p) for p in ports):
                    self._used.add(n)
                    return n
        raise RuntimeError("no free instance ports")

    def give(self, n: int) -> None:
        with self._lock:
            self._used.discard(n)


def run_one(
    draw: FlightDraw,
    out: Path,
    lim: DrawLimits,
    pool: InstancePool,
    timeout_s: float,
    cpu_quota: float | None = None,
) -> dict[str, Any]:
    """Fly and judge one drawn flight; never raises (a crash is a failed flight)."""
    fdir = out / f"flight{draw.index:04d}"
    record: dict[str, Any] = {}
    t0 = time.monotonic()
    n = pool.take()
    try:
        hook = fault_hook(draw, record, t0 + timeout_s, SPEED)
        res = fly(
            fdir,
            speed=SPEED,
            sitl_args=sitl_args(draw),
            timeout_s=timeout_s,
            instance=n,
            during=hook if draw.faults else None,
            companion_cpu_quota=cpu_quota,
        )
        result = judge_flight(res, draw, record, lim)
    except Exception as exc:  # a broken flight is a result, not the campaign's end
        result = {"index": draw.index, "above_w_bar": draw.above_w_bar, "hung": False}
        result.update(error=f"{type(exc).__name__}: {exc}", passed=False, violation=False)
        result["outcome"] = "error"
    finally:
        pool.give(n)
    result["wall_s"] = round(time.monotonic() - t0, 2)
    result["injection"] = record  # what the hook did, for --rejudge
    result["draw"] = asdict(draw)
    result["replay"] = replay_command(draw, out)
    (fdir / "result.json").write_text(json.dumps(result, indent=1))
    return result


def rejudge(fdir: Path, lim: DrawLimits) -> dict[str, Any]:
    """Judge a flown flight directory again from its logs (after a change to the judging)."""
    old = json.loads((fdir / "result.json").read_text())
    draw = FlightDraw(**{**old["draw"], "faults": tuple(Fault(**f) for f in old["draw"]["faults"])})
    runs = [fdir, *sorted(fdir.glob("run*"), key=lambda p: int(p.name[3:]))]
    summary_path = runs[-1] / "companion_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    res = FlightResult(
        fdir, None, old.get("hung", False), summary, None, None, old.get("notes", [])
    )
    record = old.get("injection") or {
        "injected": [{"kind": f["kind"]} for f in old.get("faults") or []],
        "skipped": old.get("faults_skipped", []),
    }
    result = judge_flight(res, draw, record, lim)
    result.update(wall_s=old["wall_s"], injection=record, draw=old["draw"], replay=old["replay"])
    return result


def percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def summarise(results: list[dict[str, Any]], wall_s: float, jobs: int) -> dict[str, Any]:
    within = [r for r in results if not r["above_w_bar"]]
    above = [r for r in results if r["above_w_bar"]]
    conv = [r["t_converge_s"] for r in within if r.get("t_converge_s") is not None]
    faults = [f for r in results for f in r.get("faults", [])]
    by_kind = {
        k: {
            "injected": sum(f["kind"] == k for f in faults),
            "handled": sum(f["kind"] == k and f["handled"] for f in faults),
        }
        for k in FAULT_KINDS
    }
    crossed: dict[str, int] = {}
    for r in within:
        for name in r.get("crossed", []):
            crossed[name] = crossed.get(name, 0) + 1
    flight_walls = [r["wall_s"] for r in results]
    return {
        "flights": len(results),
        "within_w_bar": len(within),
        "passed": sum(r["passed"] for r in within),
        "converged": sum(r["outcome"] == "converged" for r in within),
        "lost_to_fault": sum(r["outcome"] == "lost_to_fault" for r in within),
        "violations": sum(bool(r.get("violation")) for r in within),
        "hangs": sum(bool(r.get("hung")) for r in results),
        "errors": sum(r["outcome"] == "error" for r in results),
        "t_converge_s_median": percentile(conv, 50),
        "t_converge_s_p95": percentile(conv, 95),
        "above_w_bar": len(above),
        "above_w_bar_passed": sum(r["passed"] for r in above),
        "above_w_bar_violations": sum(bool(r.get("violation")) for r in above),
        "faults": by_kind,
        "crossed_within_w_bar": crossed,
        "wall_s": round(wall_s, 1),
        "jobs": jobs,
        "wall_s_per_flight": round(statistics.fmean(flight_walls), 2) if results else None,
        "campaign_wall_s_per_flight": round(wall_s / len(results), 2) if results else None,
    }


# ------------------------------------------------------------------------------ the report


def write_plots(results: list[dict[str, Any]], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    conv = [r["t_converge_s"] for r in results if r.get("t_converge_s") is not None]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(conv, bins=max(5, min(30, len(conv) // 2 or 1)), color="tab:blue")
    ax.set_xlabel("time to converge from servo start (s, sim)")
    ax.set_ylabel("flights")
    ax.set_title("Convergence times")
    fig.tight_layout()
    fig.savefig(out / "convergence_hist.png", dpi=100)
    plt.close(fig)
    names.append("convergence_hist.png")

    colours = {
        "converged": "tab:green",
        "handled": "tab:blue",
        "lost_to_fault": "tab:cyan",
        "not_converged": "tab:orange",
        "fault_unhandled": "tab:purple",
        "violation": "tab:red",
        "hung": "black",
        "error": "grey",
    }
    fig, ax = plt.subplots(figsize=(6, 5))
    for outcome, colour in colours.items():
        pts = [r["draw"]["position_m"] for r in results if r["outcome"] == outcome]
        for marker, above in (("o", False), ("x", True)):
            sel = [
                p
                for p, r in zip(pts, [r for r in results if r["outcome"] == outcome], strict=True)
                if r["above_w_bar"] == above
            ]
            if sel:
                label = f"{outcome}{' (above w_bar)' if above else ''}"
                ax.scatter([p[1] for p in sel], [p[0] for p in sel], c=colour, marker=marker,
                           label=label)  # fmt: skip
    ax.scatter([0], [0], marker="*", c="gold", s=150, label="target centroid")
    ax.set_xlabel("initial east (m)")
    ax.set_ylabel("initial north (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title("Initial positions by outcome")
    fig.tight_layout()
    fig.savefig(out / "initial_poses.png", dpi=100)
    plt.close(fig)
    names.append("initial_poses.png")

    judged = [r for r in results if "min_s_margin" in r]
    idx = [r["index"] for r in judged]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(idx, [r["min_s_margin"] for r in judged], "o", label="min s margin")
    ax.plot(idx, [r["min_v_margin"] for r in judged], "s", label="min v margin (m/s)")
    ax.plot(idx, [r["min_input_margin"] for r in judged], "^", label="min input margin")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(-V_TOL, color="tab:red", lw=0.8, ls="--", label=f"v tolerance -{V_TOL}")
    ax.set_xlabel("flight")
    ax.set_ylabel("bound - |value|")
    ax.legend(fontsize=7)
    ax.set_title("Smallest margins per flight (truth)")
    fig.tight_layout()
    fig.savefig(out / "margins.png", dpi=100)
    plt.close(fig)
    names.append("margins.png")
    return names


def _min_v(margins: dict[str, float] | None) -> float | None:
    vals = [v for k, v in (margins or {}).items() if k.startswith("v") and math.isfinite(v)]
    return round(min(vals), 3) if vals else None


def report_markdown(summary: dict[str, Any], results: list[dict[str, Any]], cmd: str) -> str:
    s = summary
    lines = [
        "# Reliability campaign",
        "",
        f"Command: `{cmd}`",
        "",
        "| figure | value |",
        "|---|---|",
        f"| flights | {s['flights']} ({s['within_w_bar']} within w_bar, "
        f"{s['above_w_bar']} above) |",
        f"| passed within w_bar | {s['passed']} / {s['within_w_bar']} |",
        f"| of which converged | {s['converged']} |",
        f"| of which lost to a fault (target out of view while uncommanded, target-lost "
        f"failsafe handed back) | {s['lost_to_fault']} |",
        f"| bound violations within w_bar | {s['violations']} |",
        f"| hangs | {s['hangs']} |",
        f"| errors | {s['errors']} |",
        f"| t_converge median / p95 (s) | {s['t_converge_s_median']} / {s['t_converge_s_p95']} |",
        f"| crossings within w_bar, by bound | {s['crossed_within_w_bar'] or 'none'} |",
        f"| above w_bar: passed / violations | {s['above_w_bar_passed']} / "
        f"{s['above_w_bar_violations']} |",
        f"| wall time | {s['wall_s']} s at jobs {s['jobs']}, {s['wall_s_per_flight']} s per "
        f"flight, {s['campaign_wall_s_per_flight']} s of campaign per flight |",
        "",
        "Margins are bound - |value| in the truth (velocity bound 0.5 m/s, crossing below "
        f"-{V_TOL}; inputs below -{U_TOL}) where the companion commands; failsafe windows "
        "(companion gone or link cut, from COM_OF_LOSS_T before the autopilot left OFFBOARD "
        "until servoing resumed with the target in view; or a pilot's mode) are reported apart; "
        "a bound the failsafe left crossed counts, once servoing resumed, only if it is "
        "crossed further before it is back inside.",
        "",
        "## Faults (injected / handled by the specified failsafe)",
        "",
        "| fault | injected | handled |",
        "|---|---|---|",
    ]
    for kind, f in s["faults"].items():
        lines.append(f"| {kind} | {f['injected']} | {f['handled']} |")
    lines += [
        "",
        "## Flights",
        "",
        "| # | outcome | w > w_bar | t_conv s | pose err m | min s | min v | min u | edge px |"
        " faults | failsafe s (min v there) | solve ms med/p99 | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        faults = ", ".join(f"{f['kind']}{'' if f['handled'] else ' (UNHANDLED)'}"
                           for f in r.get("faults", []))  # fmt: skip
        sm = r.get("solve_ms", {})
        lines.append(
            f"| {r['index']} | {r['outcome']} | {'yes' if r['above_w_bar'] else ''} | "
            f"{r.get('t_converge_s')} | {r.get('final_pose_error_m')} | {r.get('min_s_margin')} | "
            f"{r.get('min_v_margin')} | {r.get('min_input_margin')} | {r.get('min_edge_px')} | "
            f"{faults} | {r.get('failsafe_s')} ({_min_v(r.get('failsafe_margin_by'))}) | "
            f"{sm.get('median')}/{sm.get('p99')} | {r['wall_s']} |"
        )
    bad = [r for r in results if not r["passed"]]
    lines += ["", "## Violations and failures, with their replay commands", ""]
    if not bad:
        lines.append("None.")
    for r in bad:
        margins = {**(r.get("state_margin_by") or {}), **(r.get("input_margin_by") or {})}
        why = r.get("error") or ", ".join(
            f"{k} margin {margins.get(k)}"
            if k != "view"
            else f"target left view ({r.get('min_edge_px')} px)"
            for k in r.get("crossed", [])
        )
        if r["outcome"] == "fault_unhandled":
            why = "unhandled: " + ", ".join(f["kind"] for f in r["faults"] if not f["handled"])
        elif r["outcome"] == "not_converged":
            why = f"not converged (states {r.get('states')})"
        lines.append(
            f"- flight {r['index']} ({r['outcome']}{', above w_bar' if r['above_w_bar'] else ''})"
            f": {why}  \n  `{r['replay']}`"
        )
    lines += [
        "",
        "![convergence](convergence_hist.png) ![poses](initial_poses.png) ![margins](margins.png)",
        "",
    ]
    return "\n".join(lines)


def progress_line(done: int, total: int, results: list[dict[str, Any]], t0: float) -> str:
    elapsed = time.monotonic() - t0
    passed = sum(r["passed"] for r in results)
    eta = elapsed / done * (total - done) if done else math.nan
    return (
        f"[{done}/{total}] passed {passed} failed {done - passed} "
        f"elapsed {elapsed:.0f} s eta {eta:.0f} s"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "logs" / "campaign")
    p.add_argument("--only", type=int, default=None, help="replay flight K of --seed alone")
    p.add_argument("--flight-timeout", type=float, default=90.0, help="wall s per flight")
    p.add_argument("--profile", type=Path, default=PROFILE)
    p.add_argument("--yaw-max", type=float, default=0.8, help="|initial yaw| bound (rad)")
    p.add_argument("--rejudge", action="store_true", help="judge the flights in --out again")
    p.add_argument(
        "--companion-cpu-quota",
        type=float,
        help="run each companion in a CPU quota of this fraction of one CPU (cgroup, root)",
    )
    p.add_argument("--hogs", type=int, default=0, help="busy processes beside the flights")
    args = p.parse_args(argv)

    lim = limits_from_profile(args.profile, yaw_max_rad=args.yaw_max)
    if args.rejudge:
        t0 = time.monotonic()
        fdirs = sorted(args.out.resolve().glob("flight[0-9]*"))
        results = [rejudge(d, lim) for d in fdirs if (d / "result.json").exists()]
        with contextlib.suppress(OSError, ValueError, KeyError):
            old = json.loads((args.out / "report.json").read_text())["summary"]["wall_s"]
            t0 -= old  # the campaign's wall time, not the re-judging's
        return write_report(results, args.out.resolve(), t0, args.jobs, argv)
    camera = load_sitl_config(args.profile).camera
    indices = [args.only] if args.only is not None else list(range(args.flights))
    draws = [draw_flight(args.seed, i, lim, camera) for i in indices]
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "draws.json").write_text(json.dumps([asdict(d) for d in draws], indent=1))
    pool = InstancePool()
    results: list[dict[str, Any]] = []
    t0 = time.monotonic()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    try:
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as ex:
            futures = [
                ex.submit(run_one, d, out, lim, pool, args.flight_timeout, args.companion_cpu_quota)
                for d in draws
            ]
            for fut in as_completed(futures):
                r = fut.result()
                results.append(r)
                print(f"flight {r['index']}: {r['outcome']} ({r['wall_s']} s)", flush=True)
                print(progress_line(len(results), len(draws), results, t0), flush=True)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    return write_report(results, out, t0, args.jobs, argv)


def write_report(
    results: list[dict[str, Any]], out: Path, t0: float, jobs: int, argv: list[str] | None
) -> int:
    """report.json, report.md and the plots in ``out``; the summary printed, JSON last."""
    results.sort(key=lambda r: r["index"])
    summary = summarise(results, time.monotonic() - t0, jobs)
    cmd = " ".join(["scripts/campaign.py", *(argv if argv is not None else sys.argv[1:])])
    plots = write_plots(results, out)
    (out / "report.json").write_text(
        json.dumps({"summary": summary, "plots": plots, "flights": results}, indent=1)
    )
    md = report_markdown(summary, results, cmd)
    (out / "report.md").write_text(md)
    print()
    print(md.split("## Flights")[0].rstrip())
    for r in results:
        if not r["passed"]:
            print(f"replay flight {r['index']} ({r['outcome']}): {r['replay']}")
    keys = ("flights", "passed", "violations", "hangs", "t_converge_s_median", "t_converge_s_p95")
    last = {k: summary[k] for k in keys}
    last.update({k: v for k, v in summary.items() if k not in keys and k != "faults"})
    print(json.dumps(last))
    return 0


if __name__ == "__main__":
    sys.exit(main())
