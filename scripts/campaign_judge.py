"""The campaign's judge: one flight's outcome (bounds, view, convergence, faults handled)
from the SITL's truth log and every companion run's flight log."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from campaign_draw import DrawLimits, Fault, FlightDraw
from flightlib import PAPER_TARGET, FlightResult, transition_time

from sitl.judge import U_MAX
from sitl.truthlog import read_truth_log

V_TOL = 0.0  # m/s over the 0.5 bound: none, as tests/flightcheck.py
U_TOL = 1e-6  # IPOPT/qpOASES relax bounds by about 2e-8
POSE_TOL_M = 0.10
HOLD_MODE = 50593792  # PX4 AUTO_LOITER custom_mode
OFFBOARD_MODE = 393216
HANDING_BACK = ("finishing", "aborting", "stopping", "done")
# A resumed or restarted companion: servoing again, or searching for a target its fault hid.
RESUMED = frozenset({"servoing", "searching"})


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
