"""Fly the companion against a real autopilot's SITL, judged on that simulator's ground truth.

    PYTHONPATH=. .venv/bin/python scripts/fly_real.py --autopilot px4 --bin PX4_BIN [--flights K]
    PYTHONPATH=. .venv/bin/python scripts/fly_real.py --autopilot arducopter --bin ARDUCOPTER_BIN

PX4: the ``px4`` binary of a ``px4_sitl`` build (its SIH quadrotor: ``PX4_SIM_MODEL=sihsim_quadx
PX4_SIMULATOR=sihsim``), or ``$PX4_BIN``. ArduCopter: ``build/sitl/bin/arducopter`` of an
ArduPilot tree, or ``$ARDUCOPTER_BIN`` (the defaults file comes from the same tree, or
``--defaults``). Each flight starts the autopilot afresh, the follower camera (``sitl camera``:
the target rendered from the simulator's truth, streamed as the bundled SITL streams its
frames, a truth log in its format) and ``companion run`` with ``config/px4-sih.yaml`` or
``config/ardupilot-sitl.yaml``; the companion arms, takes off to a drawn height of 2-4 m with
the target drawn anywhere it is wholly in view (20 px inside the image) and servoes onto it.
Everything runs in a private network namespace (the script re-runs itself under ``unshare
-n`` with loopback up): both autopilots bind 0.0.0.0 and send to fixed ports.

A flight passes when the truth shows it converged within 0.05 m and 0.05 rad of the desired
pose, the target wholly in view and |v^v| <= 0.5 m/s while the companion commanded, and no
solve over its budget (0.9 delta). The last line is one JSON object: ``flights``,
``converged``, ``violations``, ``target_lost``, ``final_pose_error_m_max``,
``t_converge_s_median``, ``solve_ms_max``, with the autopilot's version.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import numpy as np  # noqa: E402
import real_autopilots as ra  # noqa: E402
import yaml  # noqa: E402
from flightlib import _Proc, derived_profile, terminate, transition_time  # noqa: E402

from sitl.judge import judge  # noqa: E402
from sitl.truthlog import read_truth_log  # noqa: E402

PROFILES = {
    "px4": ROOT / "config" / "px4-sih.yaml",
    "arducopter": ROOT / "config" / "ardupilot-sitl.yaml",
}
ENV_BIN = {"px4": "PX4_BIN", "arducopter": "ARDUCOPTER_BIN"}
POSE_TOL_M = 0.05
YAW_TOL_RAD = 0.05
V_MAX = 0.5
EDGE_PX = 20.0  # the whole target this far inside the image at the drawn start
SOLVE_BUDGET = 0.9  # of delta: the companion's hard limit on a solve (companion.servo_tick)


@dataclass(frozen=True)
class Draw:
    """One flight: takeoff height (m above home) and where the target sits (m N, E of home)."""

    index: int
    height_m: float
    target_ne: tuple[float, float]


def draw(seed: int, index: int, camera: Any, target: np.ndarray, disc_m: float) -> Draw:
    """A takeoff height in 2-4 m and a target offset from home with every disc at least
    ``EDGE_PX`` inside the image seen from above home at that height, level, heading north
    (image columns along north, rows along east)."""
    rng = random.Random(seed * 100_003 + index)
    f_px = camera.focal_length_m / camera.pixel_size_m / camera.binning
    w, h = camera.sensor_px[0] / camera.binning, camera.sensor_px[1] / camera.binning
    height = rng.uniform(2.0, 4.0)
    # Room for the target's centroid: the image's half-size less the margin, the disc and the
    # target's own half-extent, at this height.
    half_n = (w / 2 - EDGE_PX) / f_px * height - disc_m - np.abs(target[:, 0]).max()
    half_e = (h / 2 - EDGE_PX) / f_px * height - disc_m - np.abs(target[:, 1]).max()
    return Draw(index, height, (rng.uniform(-half_n, half_n), rng.uniform(-half_e, half_e)))


@dataclass
class Outcome:
    draw: Draw
    converged: bool = False
    violation: bool = False
    target_lost: bool = False
    final_pose_error_m: float = math.nan
    final_yaw_error_rad: float = math.nan
    t_converge_s: float | None = None
    min_v_margin: float = math.nan
    min_edge_px: float = math.nan
    solve_ms_max: float = math.nan
    over_budget: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return self.converged and not self.violation and not self.over_budget


def _wait_for(path: Path, predicate: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and predicate():
            return True
        time.sleep(0.2)
    return False


def _centre_sticks_when_flying(truth: Path, stop: threading.Event) -> None:
    """ArduCopter: RC throttle low until the vehicle is 1 m up (armed in GUIDED refuses a
    centred throttle in some modes), then every stick centred at 20 Hz, so the hand-back mode
    holds its height instead of following a low throttle stick down."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        centred = False
        while not stop.wait(0.05):
            if not centred and truth.exists():
                try:
                    cols = read_truth_log(truth)
                    centred = bool(cols["z"]) and min(cols["z"]) < -1.0
                except (StopIteration, ValueError, KeyError, IndexError):
                    pass  # not written yet (no header), or a row being written
            pwm = ra.RC_CENTRE if centred else (1500, 1500, 1000, 1500, 1000, 1000, 1000, 1000)
            ra.send_rc(sock, pwm)


def fly_one(args: argparse.Namespace, d: Draw, out: Path) -> Outcome:
    out.mkdir(parents=True, exist_ok=True)
    res = Outcome(d)
    if args.autopilot == "px4":
        ap = ra.px4(args.bin, out / "autopilot")
    else:
        ap = ra.arducopter(args.bin, out / "autopilot", args.defaults)
    changes: dict[str, Any] = {
        "supervisor.takeoff_altitude_m": round(d.height_m, 3),
        "supervisor.search_altitude_m": round(d.height_m, 3),
        "link.url": ap.link_url,
    }
    if args.output:
        changes["control.output.mode"] = args.output
    if args.calibrate_lag:
        # `run` waits for the autopilot's velocity estimate as long as it takes; calibrate-lag
        # waits connect_timeout_s, and ArduCopter's EKF gives velocity about 42 s after boot.
        changes["link.connect_timeout_s"] = 120.0
    for item in args.set:
        key, _, value = item.partition("=")
        changes[key] = yaml.safe_load(value)
    profile = derived_profile(out, changes, base=args.profile)
    truth = out / "truth.csv"
    procs: list[subprocess.Popen[Any]] = []
    stop = threading.Event()
    follower = companion = None
    try:
        autopilot = ra.start(ap, out / "autopilot")
        procs.append(autopilot)
        if args.param:
            ra.set_px4_params(
                args.bin, out / "autopilot", dict(p.split("=", 1) for p in args.param)
            )
        follower = _Proc(
            "camera", ra.follower_cmd(ap, profile, truth, d.target_ne), out / "camera.out", False
        )
        if not follower.ready.wait(30):
            res.notes.append("camera follower did not start")
            return res
        if ap.name == "arducopter":
            threading.Thread(
                target=_centre_sticks_when_flying, args=(truth, stop), daemon=True
            ).start()
        verb = "calibrate-lag" if args.calibrate_lag else "run"
        cmd = [sys.executable, "-m", "companion", verb, "--profile", str(profile)]
        cmd += ["--log-dir", str(out)]
        # ArduCopter's SERIAL0 (TCP 5760) holds its boot until a client connects: the companion
        # connects at once and waits there for the EKF (about 42 s) before it arms.
        companion = _Proc("companion", cmd, out / "companion.out", args.echo)
        if not _wait_for(truth, lambda: truth.stat().st_size > 200, 90):
            res.notes.append("no truth from the autopilot in 90 s")
            return res
        try:
            companion.proc.wait(timeout=args.flight_timeout)
        except subprocess.TimeoutExpired:
            res.notes.append(f"companion still running after {args.flight_timeout} s: stopped")
    finally:
        stop.set()
        if companion is not None:
            companion.stop(15)
        if follower is not None:
            follower.stop(5)
        for p in procs:
            terminate(p, 10)
    if args.calibrate_lag:
        return res
    summary = companion.json_event("companion_done") if companion is not None else None
    return _judge(res, summary, out, profile)


def _judge(res: Outcome, summary: dict[str, Any] | None, out: Path, profile: Path) -> Outcome:
    if summary is None or not (out / "truth.csv").exists():
        res.notes.append("no companion summary or no truth")
        return res
    doc = yaml.safe_load(profile.read_text())
    points = [
        (p[0] + res.draw.target_ne[0], p[1] + res.draw.target_ne[1], 0.0)
        for p in doc["target"]["points_m"]
    ]
    start = transition_time(summary, "servoing")
    end = transition_time(summary, "finishing") or transition_time(summary, "done", last=True)
    conv = transition_time(summary, "converged")
    v = judge(out / "truth.csv", out / "flight.csv", (start, end), conv, points,
              z_star=doc["desired"]["height_m"], yaw_star=doc["desired"]["yaw_rad"])  # fmt: skip
    res.final_pose_error_m = v.final_pose_error_m
    res.final_yaw_error_rad = v.final_yaw_error_rad
    res.t_converge_s = v.t_converge_s
    res.converged = (
        v.converged and v.final_pose_error_m <= POSE_TOL_M and v.final_yaw_error_rad <= YAW_TOL_RAD
    )
    res.min_v_margin = min(v.min_state_margin_by[k] for k in ("vx", "vy", "vz"))
    res.min_edge_px = v.min_edge_px
    res.violation = res.min_v_margin < 0 or not v.target_always_in_view
    res.target_lost = "target_lost" in [t["to"] for t in summary.get("transitions", [])]
    res.solve_ms_max = float(summary.get("solve_ms_max", math.nan))
    budget_ms = SOLVE_BUDGET * doc["control"]["delta_s"] * 1e3
    res.over_budget = res.solve_ms_max > budget_ms * 1.2
    (out / "verdict.json").write_text(
        json.dumps(res.__dict__ | {"draw": res.draw.__dict__}, default=str, indent=1)
    )
    return res


def autopilot_version(ap: str, binary: Path) -> str:
    """``git describe`` of the source tree the binary was built in (both build three levels
    down: ``build/px4_sitl_default/bin/px4``, ``build/sitl/bin/arducopter``)."""
    tree = binary.resolve().parents[3]
    cmd = ["git", "-C", str(tree), "describe", "--tags", "--always"]
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def report(outcomes: list[Outcome], ap: str, version: str) -> dict[str, Any]:
    print(f"\n{ap} ({version}): {len(outcomes)} flights")
    head = f"{'#':>3} {'height':>6} {'target N,E':>13} {'pass':>5} {'conv':>5} {'err m':>7} {'yaw':>6} {'t_conv':>7} {'v mrg':>7} {'edge':>6} {'lost':>5} {'solve':>7}  notes"  # noqa: E501
    print(head)
    for o in outcomes:
        d = o.draw
        t = "-" if o.t_converge_s is None else f"{o.t_converge_s:.1f}"
        print(
            f"{d.index:3d} {d.height_m:6.2f} {d.target_ne[0]:6.2f},{d.target_ne[1]:6.2f} "
            f"{o.passed!s:>5} {o.converged!s:>5} {o.final_pose_error_m:7.3f} "
            f"{o.final_yaw_error_rad:6.3f} {t:>7} {o.min_v_margin:7.3f} {o.min_edge_px:6.1f} "
            f"{o.target_lost!s:>5} {o.solve_ms_max:7.2f}  {'; '.join(o.notes)}"
        )
    conv_t = [o.t_converge_s for o in outcomes if o.converged and o.t_converge_s is not None]
    errors = [o.final_pose_error_m for o in outcomes if math.isfinite(o.final_pose_error_m)]
    return {
        "autopilot": ap,
        "version": version,
        "flights": len(outcomes),
        "passed": sum(o.passed for o in outcomes),
        "converged": sum(o.converged for o in outcomes),
        "violations": sum(o.violation for o in outcomes),
        "target_lost": sum(o.target_lost for o in outcomes),
        "over_budget": sum(o.over_budget for o in outcomes),
        "final_pose_error_m_max": round(max(errors), 4) if errors else None,
        "t_converge_s_median": round(float(np.median(conv_t)), 2) if conv_t else None,
        "solve_ms_max": round(max((o.solve_ms_max for o in outcomes), default=math.nan), 2),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--autopilot", choices=("px4", "arducopter"), required=True)
    p.add_argument(
        "--bin", type=Path, help="the autopilot's SITL binary (else $PX4_BIN / $ARDUCOPTER_BIN)"
    )
    p.add_argument("--defaults", type=Path, help="ArduCopter: the parameter defaults file")
    p.add_argument("--flights", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--only", type=int, help="fly draw K of --seed alone")
    p.add_argument(
        "--output", choices=("velocity", "attitude"), help="override control.output.mode"
    )
    p.add_argument(
        "--profile", type=Path, help="default: config/px4-sih.yaml or ardupilot-sitl.yaml"
    )
    p.add_argument("--out", type=Path, default=ROOT / "logs" / "real")
    p.add_argument("--flight-timeout", type=float, default=150.0, help="wall s per flight")
    p.add_argument("--echo", action="store_true", help="show the companion's log")
    p.add_argument(
        "--calibrate-lag",
        action="store_true",
        help="run `companion calibrate-lag` instead of the servo (one flight; prints its lags)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="PX4: set a parameter at boot (px4-param), e.g. EKF2_MAG_TYPE=1",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the profile, e.g. servo.attitude_lag_s=0.15",
    )
    return p


def calibrate(args: argparse.Namespace, world: Any, target: np.ndarray) -> int:
    """One ``companion calibrate-lag`` flight (first draw of ``--seed``: its takeoff height);
    prints the lags it fitted and, last, its JSON document."""
    d = draw(args.seed, args.only or 0, world.camera, target, world.target.disc_radius_m)
    out = args.out / "calibrate-lag"
    fly_one(args, d, out)
    text = (out / "companion.out").read_text() if (out / "companion.out").exists() else ""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    print("\n".join(ln for ln in lines if not ln.startswith("{")))
    doc = out / "calibrate_lag.json"
    if not doc.exists():
        print(f"fly_real: calibrate-lag wrote no result (see {out / 'companion.out'})")
        return 1
    print(json.dumps(json.loads(doc.read_text())))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    binary = args.bin or (
        Path(os.environ[ENV_BIN[args.autopilot]]) if ENV_BIN[args.autopilot] in os.environ else None
    )
    if binary is None or not binary.is_file():
        print(
            f"fly_real: give --bin or ${ENV_BIN[args.autopilot]} "
            f"(the {args.autopilot} SITL binary)",
            file=sys.stderr,
        )
        return 2
    args.bin = binary
    args.profile = args.profile or PROFILES[args.autopilot]
    if not ra.in_private_netns():
        if os.environ.get("FLY_REAL_NETNS"):
            print("fly_real: unshare -n gave no private network namespace", file=sys.stderr)
            return 1
        # Both autopilots bind 0.0.0.0 and send to fixed ports: a namespace of their own.
        cmd = [
            "unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"',
            sys.executable, __file__, *(argv if argv is not None else sys.argv[1:]),
        ]  # fmt: skip
        return subprocess.call(cmd, env=dict(os.environ, FLY_REAL_NETNS="1"))
    from sitl.cli import load_config

    world = load_config(args.profile, [])
    target = np.asarray(world.target.points_m, dtype=float)
    if args.calibrate_lag:
        return calibrate(args, world, target)
    indices = [args.only] if args.only is not None else list(range(args.flights))
    outcomes = []
    for i in indices:
        d = draw(args.seed, i, world.camera, target, world.target.disc_radius_m)
        print(
            f"flight {i}: takeoff to {d.height_m:.2f} m, "
            f"target at {d.target_ne[0]:.2f} N {d.target_ne[1]:.2f} E",
            flush=True,
        )
        outcomes.append(fly_one(args, d, args.out / f"flight{i:03d}"))
        o = outcomes[-1]
        print(
            f"  -> passed {o.passed}, error {o.final_pose_error_m:.3f} m, "
            f"v margin {o.min_v_margin:.3f}, lost {o.target_lost} {o.notes}",
            flush=True,
        )
    summary = report(outcomes, args.autopilot, autopilot_version(args.autopilot, args.bin))
    (args.out / "report.json").write_text(
        json.dumps(
            {
                "summary": summary,
                "flights": [o.__dict__ | {"draw": o.draw.__dict__} for o in outcomes],
            },
            default=str,
            indent=1,
        )
    )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
