"""The companion's flight log: one CSV row per control tick, on the autopilot's clock.

Columns: ``t`` (s, autopilot time), ``state`` and ``action`` of the supervisor, ``s1..s4``
(features used, after latency prediction), ``vx vy vz`` (m/s, V), ``u1..u4`` (the input sent:
h in m/s^2 V, the NMPC's less the disturbance estimate, and psidot rad/s; empty when not
servoing), ``solve_ms``, ``status``, ``iterations``,
``in_terminal_set``, ``fallback``, ``late``, ``feature_age_s``, ``frame``, ``roll pitch yaw``
(rad, attitude at the tick), ``x y z`` (m, NED, the autopilot's position estimate),
``frames_received frames_valid`` (running counts), ``verr_n verr_e verr_d`` (m/s, NED: the
autopilot's velocity error as the frames measure it, taken off its estimates), ``dist_n dist_e
dist_d`` (m/s^2, NED: the disturbance estimate the inputs sent are corrected by), ``x_pred``
(the NMPC's predicted trajectory, N+1 states "s1:s2:s3:s4:vx:vy:vz" joined by ";") and
``points`` (detected pixels of the frame used, "c:r;c:r...").
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

COLUMNS = (
    "t",
    "state",
    "action",
    "s1",
    "s2",
    "s3",
    "s4",
    "vx",
    "vy",
    "vz",
    "u1",
    "u2",
    "u3",
    "u4",
    "solve_ms",
    "status",
    "iterations",
    "in_terminal_set",
    "fallback",
    "late",
    "visibility_slack_px",
    "feature_age_s",
    "frame",
    "roll",
    "pitch",
    "yaw",
    "x",
    "y",
    "z",
    "frames_received",
    "frames_valid",
    "verr_n",
    "verr_e",
    "verr_d",
    "dist_n",
    "dist_e",
    "dist_d",
    "push_n",
    "push_e",
    "push_d",
    "x_pred",
    "points",
)


class FlightLog:
    """Appends rows; flushed every ``flush_every`` rows and on close."""

    def __init__(self, path: Path, flush_every: int = 10) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(COLUMNS)
        self._flush_every = flush_every
        self._rows = 0

    def write(self, row: dict[str, Any]) -> None:
        out = []
        for name in COLUMNS:
            v = row.get(name, "")
            if isinstance(v, float):
                v = f"{v:.7g}" if math.isfinite(v) else ""
            out.append(v)
        self._writer.writerow(out)
        self._rows += 1
        if self._rows % self._flush_every == 0:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


def read_flight_log(path: str | Path) -> list[dict[str, str]]:
    """The log's rows as dicts of strings (empty string = no value)."""
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))
