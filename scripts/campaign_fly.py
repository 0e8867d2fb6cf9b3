"""Flying one campaign flight: its own instance ports, its faults injected while it servoes,
and its result (judged) written beside its logs."""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from campaign_draw import DrawLimits, FlightDraw, replay_command, sitl_args
from campaign_judge import judge_flight
from flightlib import BASE_PORTS, PROFILE, FlightControl, _port_free, fly
from pymavlink.dialects.v20 import common as mavlink

SPEED = 2.0  # the integration tests' speed: faster lets the companion's wall time eat sim time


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
    sitl_nice: int = 0,
    profile: Path = PROFILE,
) -> dict[str, Any]:
    """Fly and judge one drawn flight with ``profile`` (the SITL's and the companion's);
    never raises (a crash is a failed flight)."""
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
            sitl_nice=sitl_nice,
            profile=profile,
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
    fdir.mkdir(parents=True, exist_ok=True)  # a flight that broke early never made it
    (fdir / "result.json").write_text(json.dumps(result, indent=1))
    return result
