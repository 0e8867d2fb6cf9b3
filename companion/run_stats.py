"""The run statistics: counts and timings of one run's frames, solves, holds and latency,
and their summary (the ``companion_done`` line and ``companion_summary.json``)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


# The stages of a frame's latency, in the order a frame passes them (autopilot clock): camera
# (capture to the frame in the companion's loop: exposure, encoding, transport, and decoding
# where the source decodes), vision (decoding if not done, detection, moments, two hand-offs),
# wait (features to the tick that uses them), solve (the tick: prediction, the NMPC solve and
# its two hand-offs) and send (the setpoint built and written to the link).
LATENCY_STAGES = ("camera", "vision", "wait", "solve", "send")


@dataclasses.dataclass
class Stats:
    frames: int = 0
    frames_valid: int = 0
    frames_dropped: int = 0  # gaps in frame numbers
    rejected: dict[str, int] = dataclasses.field(default_factory=dict)
    solves: int = 0
    late_solves: int = 0
    busy_ticks: int = 0  # ticks that found the worker still on an older solve
    stale_ticks: int = 0  # ticks whose state was older than servo.max_state_age_s: no solve
    holds: int = 0  # servo ticks that held: no new input and no plan valid for the state
    input_gap_ms_max: float = 0.0  # the longest time between two inputs applied (autopilot)
    prepared: int = 0  # preparations between frames that converged (next solve starts there)
    fallbacks: int = 0
    solve_ms: list[float] = dataclasses.field(default_factory=list)
    late_solve_ms: list[float] = dataclasses.field(default_factory=list)  # finished late
    solve_cpu_ms: list[float] = dataclasses.field(default_factory=list)  # every one, its CPU
    latency_ms: list[float] = dataclasses.field(default_factory=list)
    stage_ms: dict[str, list[float]] = dataclasses.field(
        default_factory=lambda: {name: [] for name in LATENCY_STAGES}
    )

    def summary(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "frames_valid": self.frames_valid,
            "frames_dropped": self.frames_dropped,
            "rejected": self.rejected,
            "solves": self.solves,
            "late_solves": self.late_solves,
            "busy_ticks": self.busy_ticks,
            "stale_ticks": self.stale_ticks,
            "holds": self.holds,
            "input_gap_ms_max": round(self.input_gap_ms_max, 1),
            "prepared": self.prepared,
            "fallbacks": self.fallbacks,
            "solve_ms_median": round(_percentile(self.solve_ms, 50), 4),
            "solve_ms_p99": round(_percentile(self.solve_ms, 99), 4),
            # Over every solve that finished, late ones included: what the budget bounds.
            "solve_ms_max": round(max(self.solve_ms + self.late_solve_ms, default=math.nan), 4),
            # The solver thread's own CPU time: what the budget bounds on a host that holds
            # the thread off (another process, a CPU quota).
            "solve_cpu_ms_p95": round(_percentile(self.solve_cpu_ms, 95), 4),
            "solve_cpu_ms_max": round(max(self.solve_cpu_ms, default=math.nan), 4),
            "latency_ms_median": round(_percentile(self.latency_ms, 50), 3),
            "latency_ms_p99": round(_percentile(self.latency_ms, 99), 3),
            "latency_stages_ms": {
                name: {
                    "median": round(_percentile(v, 50), 3),
                    "p99": round(_percentile(v, 99), 3),
                }
                for name, v in self.stage_ms.items()
            },
        }
