"""The campaign's judge on synthetic logs: a fault that leaves the target out of view while
the vehicle is uncommanded ends as ``lost_to_fault`` (the specified target-lost failsafe),
and the same flight without the fault as ``not_converged``."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from campaign_draw import Fault, draw_flight, limits_from_profile
from campaign_judge import HOLD_MODE, OFFBOARD_MODE, excuse_the_return, judge_flight
from flightlib import PROFILE, FlightResult

from sitl.cli import load_config

TRUTH_COLUMNS = [
    "t",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "yaw",
    "custom_mode",
    "points_in_image",
    "min_edge_px",
]


def _write(path: Path, header: list[str], rows: list[list[object]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _flight(tmp_path: Path, *, target_leaves: bool) -> Path:
    """Servo 1-2 s, the companion is killed at 2 s, the autopilot holds from 3 s, a restart
    servoes from 5 s; with ``target_leaves`` the target is out of view from 2.5 s on and the
    restarted companion loses it and hands back."""
    out = tmp_path / ("leaves" if target_leaves else "stays")
    truth = []
    for i in range(0, 130):
        t = i * 0.1
        mode = OFFBOARD_MODE if 1.0 <= t < 3.0 or 5.0 <= t < 11.0 else HOLD_MODE
        seen = 0 if target_leaves and t >= 2.5 else 1
        truth.append([round(t, 2), 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0, mode, seen, 50.0 * seen])
    _write(out / "truth.csv", TRUTH_COLUMNS, truth)
    cols = ["t", "state", "u1", "u2", "u3", "u4", "solve_ms"]
    _write(out / "flight.csv", cols, [[t / 10, "servoing", 0, 0, 0, 0, 1.0] for t in range(10, 20)])
    later = ["servoing"] * 10 + (["target_lost"] * 50 + ["aborting"] if target_leaves else [])
    rows = [[5.0 + 0.1 * k, st, 0, 0, 0, 0, 1.0] for k, st in enumerate(later)]
    _write(out / "run2" / "flight.csv", cols, rows)
    return out


@pytest.mark.parametrize("leaves", [True, False])
def test_a_target_lost_while_uncommanded_is_lost_to_fault(tmp_path: Path, leaves: bool) -> None:
    lim = limits_from_profile(PROFILE)
    draw = draw_flight(1, 0, lim, load_config(PROFILE, []).camera)
    draw = dataclasses.replace(
        draw, above_w_bar=False, faults=(Fault("companion_killed", 1.0, 2.0),)
    )
    out = _flight(tmp_path, target_leaves=leaves)
    done = 11.1 if leaves else 6.0
    summary = {"transitions": [{"t": 5.0, "to": "servoing"}, {"t": done, "to": "done"}]}
    res = FlightResult(out, 0, False, summary, None, None, [])
    record = {"injected": [{"kind": "companion_killed", "run": 1}]}
    result = judge_flight(res, draw, record, lim)
    assert result["faults"] == [{"kind": "companion_killed", "handled": True}]
    assert not result["converged"]
    if leaves:
        assert result["outcome"] == "lost_to_fault" and result["passed"]
    else:
        # The target stayed in view: not converging is the companion's failure.
        assert result["outcome"] == "not_converged" and not result["passed"]


def test_a_pilot_taking_over_between_two_ticks_is_a_handled_takeover(tmp_path: Path) -> None:
    # The GCS switched to POSCTL while the companion was handing back after converging: the
    # flight log has only servoing ticks, the supervisor's transitions have the takeover.
    lim = limits_from_profile(PROFILE)
    draw = draw_flight(1, 0, lim, load_config(PROFILE, []).camera)
    draw = dataclasses.replace(draw, above_w_bar=False, faults=(Fault("gcs_takeover", 1.0, 0.0),))
    out = tmp_path / "takeover"
    truth = [
        [round(0.1 * i, 2), 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, OFFBOARD_MODE, 1, 50.0]
        for i in range(10, 60)
    ]
    _write(out / "truth.csv", TRUTH_COLUMNS, truth)
    cols = ["t", "state", "u1", "u2", "u3", "u4", "solve_ms"]
    _write(out / "flight.csv", cols, [[k / 10, "servoing", 0, 0, 0, 0, 1.0] for k in range(10, 59)])
    record = {"injected": [{"kind": "gcs_takeover", "run": 1}]}

    def judged(*states: str) -> list[dict[str, object]]:
        transitions = [{"t": 1.0 + 0.01 * k, "to": st} for k, st in enumerate(states)]
        res = FlightResult(out, 0, False, {"transitions": transitions}, None, None, [])
        return judge_flight(res, draw, record, lim)["faults"]

    took = judged("servoing", "converged", "finishing", "pilot_took_over", "done")
    assert took == [{"kind": "gcs_takeover", "handled": True}]
    # Taken back after the takeover: not what the failsafe specifies.
    again = judged("servoing", "pilot_took_over", "priming", "servoing", "done")
    assert again == [{"kind": "gcs_takeover", "handled": False}]


def test_a_bound_the_failsafe_left_crossed_counts_only_if_crossed_further() -> None:
    # s1's margin in two commanded stretches (rows 0-5 and 6-8), s2 inside throughout. The
    # first starts 0.1 outside (a failsafe flew it there): going 0.02 further out counts, the
    # way back in does not; once inside, leaving again counts in full.
    s1 = [-0.1, -0.05, -0.12, 0.1, -0.01, 0.2, -0.3, -0.2, 0.05]
    margins = np.column_stack([s1, np.full(len(s1), 0.5)])
    out = excuse_the_return(margins, np.array([0, 6]))
    np.testing.assert_allclose(out[:, 0], [0.0, 0.05, -0.02, 0.1, -0.01, 0.2, 0.0, 0.1, 0.05])
    np.testing.assert_array_equal(out[:, 1], margins[:, 1])
    # A stretch that starts inside is judged as it is.
    np.testing.assert_array_equal(excuse_the_return(margins[3:], np.array([0])), margins[3:])


def test_after_the_hand_back_the_autopilots_hold_is_not_judged(tmp_path: Path) -> None:
    # Servoing 1-5 s, the target lost, the hand-back's LOITER from 6 s; on its drifting
    # estimate the target leaves the image at 7 s, before the companion logs done at 9 s.
    lim = limits_from_profile(PROFILE)
    draw = draw_flight(1, 0, lim, load_config(PROFILE, []).camera)
    draw = dataclasses.replace(draw, above_w_bar=False, faults=())
    out = tmp_path / "abort"
    truth = []
    for i in range(10, 100):
        t = round(0.1 * i, 2)
        mode = OFFBOARD_MODE if t < 6.0 else HOLD_MODE
        seen = 0 if t >= 7.0 else 1
        truth.append([t, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0, mode, seen, 50.0 * seen - 10.0])
    _write(out / "truth.csv", TRUTH_COLUMNS, truth)
    cols = ["t", "state", "u1", "u2", "u3", "u4", "solve_ms"]
    states = ["servoing"] * 40 + ["target_lost"] * 10 + ["aborting"] * 30
    rows = [[1.0 + 0.1 * k, st, 0, 0, 0, 0, 1.0] for k, st in enumerate(states)]
    _write(out / "flight.csv", cols, rows)
    transitions = [{"t": 1.0, "to": "servoing"}, {"t": 5.0, "to": "target_lost"}]
    transitions += [{"t": 5.9, "to": "aborting"}, {"t": 9.0, "to": "done"}]
    res = FlightResult(out, 0, False, {"transitions": transitions}, None, None, [])
    result = judge_flight(res, draw, {"injected": []}, lim)
    assert result["target_always_in_view"] and not result["violation"]
