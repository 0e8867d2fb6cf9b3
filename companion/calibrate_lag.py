"""``companion calibrate-lag --profile P [--instance N] [--log-dir D] [--tilt-deg 3] [--steps 4]
[--thrust-doublets 2]``:
measure the lags the servo's profile keys ``servo.attitude_lag_s``, ``thrust_lag_s`` and
``actuation_delay_s`` describe.

With the vehicle hovering (taken off to ``supervisor.takeoff_altitude_m`` first only when the
profile allows arming, ``supervisor.auto``; never armed otherwise), it streams level attitude
setpoints at the profile's hover thrust, takes OFFBOARD, and flies ``--steps`` roll and as
many pitch excursions of +-``--tilt-deg`` (each held 1 s, level 1 s between, back to the
start point after every pair) and ``--thrust-doublets`` doublets of +-8 % of the hover
thrust (recentred after every pair; with 1 cm/s of velocity noise at 30-50 Hz, six steps
put the thrust's mean delay within about 3 ms, one standard deviation); then it
hands the vehicle back (hold), as the daemon does on exit. Every step is fitted with a pure
delay and a first-order lag, and its mean delay measured (:mod:`companion.lagfit`): the tilt
on the ATTITUDE telemetry, the thrust on the derivative of the LOCAL_POSITION_NED velocity
(fitted as the velocity itself), both against the setpoints' send times on the autopilot's
clock as the companion estimates it (the clock the servo plans on). The profile's values
are the mean delays, split into the pure delay the thrust steps show and the lags
(:class:`companion.lagfit.LagEstimate`).

Prints a table per step (axis, amplitude, delay, tau, mean delay, gain, residual), the YAML
lines to paste into the profile's ``servo:`` section and, as the last line, one JSON object
(``attitude_lag_s``, ``thrust_lag_s``, ``actuation_delay_s``, ``fit_rms_rad``, ...).
Exit status: 0 measured and handed back; 1 at run time (no telemetry, not flying without
permission to arm, OFFBOARD refused, the pilot or GCS left OFFBOARD, a safety limit, SIGINT,
no usable step); 2 for a bad profile or option.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from companion.cli import parse_tool_args
from companion.lag_plan import MAX_TILT_DEG, THRUST_DOUBLETS
from companion.schema import ProfileError

MAX_STEPS = 10


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion calibrate-lag",
        description="Measure the attitude loop's and the thrust's lag (servo.*_lag_s).",
    )
    p.add_argument("--profile", required=True, type=Path)
    p.add_argument("--instance", type=int, default=0, help="SITL instance: offsets ports, ids")
    p.add_argument("--log-dir", type=Path, help="samples, setpoints, .tlog and result go here")
    p.add_argument(
        "--tilt-deg", type=float, default=3.0, help=f"tilt step (deg, at most {MAX_TILT_DEG:g})"
    )
    p.add_argument(
        "--steps", type=int, default=4, help=f"excursions per axis, 1..{MAX_STEPS} (alternating)"
    )
    p.add_argument(
        "--thrust-doublets",
        type=int,
        default=THRUST_DOUBLETS,
        help=f"thrust doublets, 1..{MAX_STEPS} (three fitted steps each)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _bad_args(args: argparse.Namespace) -> str | None:
    if not 0 <= args.instance <= 200:
        return "--instance must be in 0..200"
    if not (math.isfinite(args.tilt_deg) and 0.5 <= args.tilt_deg <= MAX_TILT_DEG):
        return f"--tilt-deg must be in 0.5..{MAX_TILT_DEG:g} (a bounded test, not a flight)"
    if not 1 <= args.steps <= MAX_STEPS:
        return f"--steps must be in 1..{MAX_STEPS}"
    if not 1 <= args.thrust_doublets <= MAX_STEPS:
        return f"--thrust-doublets must be in 1..{MAX_STEPS}"
    return None


def _step_rows(fits: list[Any]) -> list[dict[str, Any]]:
    return [
        {
            "axis": f.axis,
            "amplitude": round(f.amplitude, 5),
            "delay_s": _r(f.delay_s),
            "tau_s": _r(f.tau_s),
            "mean_delay_s": _r(f.mean_delay_s),
            "t2_s2": _r(f.t2_s2, 6),
            "gain": _r(f.gain, 3),
            "rms": _r(f.rms, 6),
            "samples": f.samples,
            "used": f.ok,
            "reason": f.reason,
        }
        for f in fits
    ]


def _r(v: float, nd: int = 4) -> float | None:
    return round(v, nd) if math.isfinite(v) else None


def format_table(fits: list[Any]) -> str:
    """One row per fitted step: tilt amplitudes in deg (residual in deg), thrust ones in m/s^2
    of NED z acceleration (residual in m/s of velocity)."""
    head = (
        f"{'#':>2} {'axis':<6} {'amplitude':>13} {'delay ms':>9} {'tau ms':>8} {'mean ms':>8}"
        f" {'gain':>6} {'residual':>14}  used"
    )
    lines = [head, "-" * len(head)]
    for i, f in enumerate(fits, 1):
        thrust = f.axis == "thrust"
        amp = f"{f.amplitude:+.2f} m/s^2" if thrust else f"{math.degrees(f.amplitude):+.2f} deg"
        res = f"{f.rms:.4f} m/s" if thrust else f"{math.degrees(f.rms):.3f} deg"

        def ms(v: float) -> str:
            return f"{v * 1e3:.1f}" if math.isfinite(v) else "-"

        lines.append(
            f"{i:>2} {f.axis:<6} {amp:>13} {ms(f.delay_s):>9} {ms(f.tau_s):>8}"
            f" {ms(f.mean_delay_s):>8} {f.gain:>6.2f} {res:>14}  {'yes' if f.ok else f.reason}"
        )
    lines.append(
        "delay, tau: the first-order-plus-delay fit; mean: the mean delay (tilt: the area"
        " between command and response; thrust: delay + tau; the summary's: of all fitted together)"
    )
    return "\n".join(lines)


def yaml_lines(est: Any) -> str:
    """The ``servo:`` lines to paste into the profile."""
    how = "thrust steps" if est.pure_delay_resolved else "not resolved by the thrust steps"
    return "\n".join(
        [
            "servo:  # measured by `companion calibrate-lag`",
            f"  actuation_delay_s: {est.actuation_delay_s:.3f}"
            f"   # pure delay ({how}); add the NMPC's solve time",
            f"  attitude_lag_s: {est.attitude_lag_s:.3f}"
            f"      # tilt mean delay {est.attitude_mean_delay_s:.3f} s minus the pure delay",
            f"  attitude_lag_t2_s2: {est.attitude_lag_t2_s2:.4f}"
            f" # T2 of 1/(1 + T1 s + T2 s^2) matching the tilt (delay taken out)",
            f"  thrust_lag_s: {est.thrust_lag_s:.3f}"
            f"        # vertical mean delay {est.thrust_mean_delay_s:.3f} s minus the pure delay",
        ]
    )


def write_log(log_dir: Path, rec: Any) -> None:
    """``lag_samples.csv``: every recorded sample (t autopilot s, kind, segment, values)."""
    with (log_dir / "lag_samples.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "kind", "segment", "a", "b", "c"])
        for t, roll, pitch in rec.attitude:
            w.writerow([t / 1e6, "attitude_roll_pitch_rad", "", roll, pitch, ""])
        for t, v in rec.velocity:
            w.writerow([t / 1e6, "velocity_ned_m_s", "", *v])
        for t, seg in rec.sent:
            s = rec.segments[seg]
            w.writerow([t / 1e6, f"sent_{s.kind}", seg, s.roll_rad, s.pitch_rad, s.thrust_offset])


def analyse(rec: Any) -> tuple[list[Any], Any | None, str | None]:
    """(fits, estimate or None, error or None) of a recording."""
    from companion.lag_plan import step_specs
    from companion.lagfit import estimate_lags, fit_steps

    fits = fit_steps(step_specs(rec.segments, rec.segment_starts_us()), rec.attitude, rec.velocity)
    steps = [*fits.tilt, *fits.thrust]
    try:
        return steps, estimate_lags(fits), None
    except ValueError as exc:
        return steps, None, str(exc)


def _result(profile: Any, args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    """Fly, fit, print; (exit status, JSON document)."""
    from companion.lag_flight import AbortError, LagFlight
    from companion.link.errors import LinkError, ProfileMismatchError

    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "ok": False,
        "tilt_deg": args.tilt_deg,
        "steps_per_axis": args.steps,
        "thrust_doublets": args.thrust_doublets,
    }
    tilt = math.radians(args.tilt_deg)
    try:
        flight = LagFlight(
            profile, args.instance, tilt, args.steps, args.log_dir, args.thrust_doublets
        )
    except ProfileError as exc:
        print(f"companion calibrate-lag: {exc}", file=sys.stderr)
        return 2, {**doc, "error": str(exc)}
    except LinkError as exc:
        print(f"companion calibrate-lag: link: {exc}", file=sys.stderr)
        return 1, {**doc, "error": str(exc)}
    try:
        rec = asyncio.run(flight.run())
    except ProfileMismatchError as exc:
        print(f"companion calibrate-lag: profile: {exc}", file=sys.stderr)
        return 2, {**doc, "error": str(exc)}
    except (AbortError, LinkError) as exc:
        print(f"companion calibrate-lag: {exc}", file=sys.stderr)
        doc.update(error=str(exc), handed_back=flight.handed_back, notes=flight.notes)
        if args.log_dir is not None:
            write_log(args.log_dir, flight.rec)
        return 1, doc
    if args.log_dir is not None:
        write_log(args.log_dir, rec)
    fits, est, error = analyse(rec)
    doc.update(handed_back=flight.handed_back, notes=flight.notes, steps=_step_rows(fits))
    print(format_table(fits))
    if est is None:
        print(f"companion calibrate-lag: {error}", file=sys.stderr)
        return 1, {**doc, "error": error}
    figures = {k: v for k, v in dataclasses.asdict(est).items() if k != "warnings"}
    doc.update(ok=True, **{k: _rounded(v) for k, v in figures.items()})
    doc["warnings"] = list(est.warnings)
    if profile.control.output.mode == "velocity":
        doc["warnings"].append(
            "the profile flies velocity setpoints (control.output.mode: velocity): these are"
            " the attitude loop's and the thrust's lags; the autopilot's velocity loops add"
            " their own on top"
        )
    print()
    print(f"tilt mean delay {est.attitude_mean_delay_s:.3f} s (per axis: "
          + ", ".join(f"{a} {v:.3f} s" for a, v in est.per_axis_mean_delay_s.items())
          + f"), fit residual {math.degrees(est.fit_rms_rad):.3f} deg RMS")  # fmt: skip
    resolved = "" if est.pure_delay_resolved else ", not resolved: 0 used"
    print(f"thrust mean delay {est.thrust_mean_delay_s:.3f} s, pure delay (steps together)"
          f" {est.thrust_delay_s:.3f} s{resolved}")  # fmt: skip
    for w in doc["warnings"] + flight.notes:
        print(f"warning: {w}")
    print()
    print(yaml_lines(est))
    return 0, doc


def _rounded(v: Any) -> Any:
    if isinstance(v, float):
        return _r(v, 5)
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return v


def main(argv: list[str]) -> int:
    """Run ``companion calibrate-lag``; returns the exit status."""
    args = parse_tool_args(_parser(), argv)
    if isinstance(args, int):
        return args
    bad = _bad_args(args)
    if bad is not None:
        print(f"companion calibrate-lag: {bad}", file=sys.stderr)
        return 2
    from companion.profile import load_profile

    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        print(f"companion calibrate-lag: {args.profile}: {exc}", file=sys.stderr)
        return 2
    code, doc = _result(profile, args)
    if args.log_dir is not None:
        (args.log_dir / "calibrate_lag.json").write_text(json.dumps(doc, indent=1))
    print(json.dumps(doc))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
