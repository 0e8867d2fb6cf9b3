"""Ground-truth log of a SITL run (CSV), for tests and the campaign; never read by the companion.

One row per ``1/rate`` s of simulation time. Columns (NED, FRD body, SI units):
``t`` (s), ``x y z`` (m), ``vx vy vz`` (m/s), ``qw qx qy qz`` (body -> NED), ``roll pitch yaw``
(rad, ZYX), ``p q r`` (rad/s, FRD), ``wx wy wz`` (disturbance, m/s^2 NED), ``armed``,
``custom_mode``, ``landed_state``, ``target_hidden``, ``points_in_image`` (1 if every target
point projects inside the image), ``min_edge_px`` (smallest distance of a projected point to the
image border, negative when outside), ``frame_number`` (last rendered frame, -1 without camera),
then the error of the autopilot's estimate (estimate minus truth): ``est_dx est_dy est_dz`` (m),
``est_dvx est_dvy est_dvz`` (m/s), ``est_droll est_dpitch est_dyaw`` (rad, ZYX, wrapped),
then ``wind_n wind_e wind_d`` (the air's velocity, m/s NED) and ``fwx fwy fwz`` (the drag
force on the air-relative velocity per mass, m/s^2 NED: the wind's push plus the drag of the
vehicle's own motion; docs/sitl-wind.md). New columns go at the end: readers index by name.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "qw",
    "qx",
    "qy",
    "qz",
    "roll",
    "pitch",
    "yaw",
    "p",
    "q",
    "r",
    "wx",
    "wy",
    "wz",
    "armed",
    "custom_mode",
    "landed_state",
    "target_hidden",
    "points_in_image",
    "min_edge_px",
    "frame_number",
    # appended last, so readers by position of the older columns keep working
    "est_dx",
    "est_dy",
    "est_dz",
    "est_dvx",
    "est_dvy",
    "est_dvz",
    "est_droll",
    "est_dpitch",
    "est_dyaw",
    "wind_n",
    "wind_e",
    "wind_d",
    "fwx",
    "fwy",
    "fwz",
)


class TruthLog:
    """Appends rows as the simulation runs; flushed once a second of sim time and on close."""

    def __init__(self, path: Path, rate_hz: float) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(COLUMNS)
        self._period = 1.0 / rate_hz
        self._next = 0.0
        self._next_flush = 1.0

    def due(self, t: float) -> bool:
        return t + 1e-9 >= self._next

    def write(self, t: float, row: tuple[Any, ...]) -> None:
        """One row of COLUMNS' values in order; trailing columns a writer has no value for
        (the follower camera knows neither the estimate error nor the wind of the other
        simulator) are NaN."""
        if len(row) > len(COLUMNS):
            raise ValueError(f"{len(row)} values for {len(COLUMNS)} truth-log columns")
        self._next = max(self._next + self._period, t)
        self._writer.writerow(
            [f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else v for v in row]
            + ["nan"] * (len(COLUMNS) - len(row))
        )
        if t >= self._next_flush:
            self._file.flush()
            self._next_flush = t + 1.0

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


def read_truth_log(path: str | Path) -> dict[str, list[float]]:
    """The log as columns of floats (for tests and reports)."""
    with Path(path).open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        cols: dict[str, list[float]] = {name: [] for name in header}
        for row in reader:
            for name, value in zip(header, row, strict=True):
                cols[name].append(float(value))
    return cols
