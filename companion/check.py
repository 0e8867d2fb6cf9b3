"""``companion check --profile P [--instance N]``: test a rig on the bench, propellers off.

Opens the profile's link and camera, reports what it found and exits without commanding
anything (it only asks for the profile's stream rates, as ``companion run`` does):
- link: autopilot and vehicle type, system id, flight mode, armed and landed state, the
  autopilot clock's rate, and the measured rate of every stream (Hz of the autopilot clock,
  over a window long enough for the slowest requested stream: :func:`sampling_window_s`);
  without a link (a port in use, no autopilot) nothing more is tried;
- camera: source, resolution and binning, frames received and their rate;
- detection: on live frames, with the attitude at each frame's capture time: the points found,
  s and the moment a (next to the profile's a*).

Prints a readable report and, as the last line, one JSON object (``ok``, ``link``,
``camera``, ``detection``). Exit status: 0 when the link, the camera and the target were all
found, 1 otherwise, 2 for a bad profile or option.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.cli import parse_tool_args
from companion.schema import ProfileError

REQUIRED_STREAMS = ("HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
MIN_WINDOW_S = 2.0  # wall seconds of sampling at least, by default


def _enum_name(enum: str, value: int | None) -> str:
    if value is None:
        return "none"
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion check", description=__doc__.splitlines()[0])
    p.add_argument("--profile", required=True, type=Path)
    p.add_argument("--instance", type=int, default=0, help="SITL instance: offsets ports, ids")
    p.add_argument(
        "--duration",
        type=float,
        help="wall seconds to sample streams and frames (default: long enough for the slowest"
        " stream of link.stream_rates_hz, at least 2)",
    )
    p.add_argument(
        "--timeout", type=float, default=10.0, help="wall seconds to wait for healthy telemetry"
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


async def _check_link(link: Any, timeout_s: float) -> dict[str, Any]:
    from companion.link.errors import LinkError

    out: dict[str, Any] = {"url": link.cfg.url, "found": False}
    try:
        await link.connect()  # bounded by link.connect_timeout_s
    except LinkError as exc:
        out["error"] = str(exc)
        return out
    out["found"] = True
    try:
        await link.wait_healthy(timeout_s)
        out["healthy"] = True
    except LinkError as exc:
        out["healthy"] = False
        out["error"] = str(exc)
    return out


def sampling_window_s(
    duration_s: float | None, requested_hz: dict[str, float], clock_rate: float
) -> float:
    """Wall seconds to sample streams and frames: ``duration_s`` if given, else at least
    MIN_WINDOW_S and long enough for the slowest requested stream (Hz of the autopilot clock,
    which runs ``clock_rate`` times the wall clock) to arrive MIN_SAMPLES times, with half a
    period to spare."""
    from companion.rig import MIN_SAMPLES

    if duration_s is not None:
        return duration_s
    slowest = min((hz for hz in requested_hz.values() if hz > 0), default=None)
    if slowest is None:
        return MIN_WINDOW_S
    return max(MIN_WINDOW_S, (MIN_SAMPLES + 0.5) / slowest / max(clock_rate, 1e-3))


def _link_facts(link: Any, rates: dict[str, float | None]) -> dict[str, Any]:
    s = link.state
    return {
        "system_id": link.cfg.target_system,
        "autopilot": _enum_name("MAV_AUTOPILOT", s.autopilot_type),
        "vehicle_type": _enum_name("MAV_TYPE", s.vehicle_type),
        "mode": s.mode_label,
        "armed": s.armed,
        "landed_state": _enum_name("MAV_LANDED_STATE", s.landed_state),
        "clock_rate": round(link.clock.rate, 3) if link.clock.rate_known else None,
        "rates_hz": {k: None if v is None else round(v, 2) for k, v in rates.items()},
        "missing_streams": [name for name in REQUIRED_STREAMS if name not in rates],
        "position_ned_m": [round(c, 3) for c in s.position_ned] if s.position_ned else None,
    }


async def run_check(
    profile: Any, instance: int, duration_s: float | None, timeout_s: float
) -> dict:
    """Open link and camera of ``profile``, sample for ``duration_s`` (None: as long as the
    slowest requested stream needs, :func:`sampling_window_s`); the report as a dict. Without
    a link the camera is not opened: the report is complete at once."""
    from companion.link.config import with_instance
    from companion.rig import CountingLink, collect_features, vision_for_instance
    from companion.vision.frame import FrameSourceError
    from companion.vision.pipeline import VisionPipeline
    from companion.vision.sources import make_frame_source

    vision = vision_for_instance(profile.vision, instance)
    pipeline = VisionPipeline(profile.camera, profile.target, vision, profile.desired)
    link = CountingLink(with_instance(profile.link, instance))
    link.add_attitude_sink(pipeline.history)
    report: dict[str, Any] = {}
    frames = None

    def clock_us() -> int:
        now = link.autopilot_time_us()
        return int(now) if now is not None else 0

    source = make_frame_source(vision, profile.camera, clock_us)
    camera: dict[str, Any] = {"source": getattr(source, "name", str(vision.source.kind))}
    try:
        report["link"] = await _check_link(link, timeout_s)
        if not report["link"]["found"]:
            # A port taken or no autopilot: the link's error says it all, and waiting for
            # frames (stamped on the autopilot's clock) would double the wait.
            camera.update(found=False, error="not checked: no link")
            report.update(camera=camera, detection=_detection(None, pipeline), ok=False)
            return report
        rate = link.clock.rate if link.clock.rate_known else 1.0
        window_s = sampling_window_s(duration_s, profile.link.stream_rates_hz, rate)
        report["link"]["sampled_s"] = round(window_s, 2)
        mark = link.mark()
        try:
            async with asyncio.timeout(timeout_s):
                await source.open()
        except (FrameSourceError, TimeoutError) as exc:
            camera.update(found=False, error=str(exc) or "open timed out")
        else:
            try:
                # At least the window: the stream rates are measured over the same one.
                frames = await collect_features(
                    source, pipeline, 1, timeout_s + window_s, min_wall_s=window_s
                )
            finally:
                await source.close()
        if time.monotonic() < mark + window_s:  # the camera failed early: sample on
            await asyncio.sleep(mark + window_s - time.monotonic())
        report["link"].update(_link_facts(link, link.rates_since(mark)))
    finally:
        await link.close()
    if frames is not None:
        camera["found"] = frames.frames > 0
        camera["frames"] = frames.frames
        if frames.shape is not None:
            camera["resolution_px"] = [frames.shape[1], frames.shape[0]]
            camera["channels"] = frames.shape[2] if len(frames.shape) == 3 else 1
            camera["binning"] = frames.binning
        rate = frames.frame_rate_hz
        camera["frame_rate_hz"] = round(rate, 2) if rate is not None else None
        camera["timeouts"] = frames.timeouts
    report["camera"] = camera
    report["detection"] = _detection(frames, pipeline)
    link_ok = bool(report["link"].get("healthy")) and not report["link"].get("missing_streams")
    report["ok"] = link_ok and bool(camera.get("found")) and report["detection"]["found"]
    return report


def _detection(frames: Any, pipeline: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"found": False, "a_star_m2": pipeline.model.a_star_m2}
    if frames is None:
        return out
    out["valid_frames"] = len(frames.results)
    out["rejected"] = dict(frames.rejected)
    last = frames.last_rejected
    if not frames.results and last is not None and last.points_px is not None:
        # Points were found but s could not be formed (no attitude at the capture time, say).
        out["points_without_features"] = len(last.points_px)
        out["reason"] = f"{last.reason}: {last.detail}"
    if frames.results:
        r = frames.results[-1]
        out.update(
            found=True,
            points=len(r.points_px) if r.points_px is not None else 0,
            points_px=[[round(float(c), 2), round(float(w), 2)] for c, w in r.points_px],
            s=[round(float(v), 5) for v in r.s],
            a_m2=r.a_m2,
            roll_pitch_deg=[round(math.degrees(v), 2) for v in r.roll_pitch_rad or (0.0, 0.0)],
        )
    return out


def format_report(report: dict[str, Any]) -> str:
    """The report as a readable table."""
    lines = []
    link = report["link"]
    lines.append(f"{'link':<24} {link['url']}: {'found' if link['found'] else 'NOT FOUND'}")
    if link.get("error"):
        lines.append(f"{'':<24} {link['error']}")
    if link["found"]:
        for key in ("system_id", "autopilot", "vehicle_type", "mode", "armed", "landed_state"):
            lines.append(f"  {key:<22} {link.get(key)}")
        lines.append(f"  {'clock rate':<22} {link.get('clock_rate')} autopilot s per wall s")
        lines.append(f"  {'stream':<30} {'Hz (autopilot clock)':>20}  (over {link['sampled_s']} s)")
        for name, hz in link.get("rates_hz", {}).items():
            lines.append(f"  {name:<30} {'too few samples' if hz is None else f'{hz:.2f}':>20}")
        if link.get("missing_streams"):
            lines.append(f"  MISSING: {', '.join(link['missing_streams'])}")
    cam = report["camera"]
    lines.append(f"{'camera':<24} {cam['source']}: {'found' if cam.get('found') else 'NOT FOUND'}")
    if cam.get("error"):
        lines.append(f"{'':<24} {cam['error']}")
    for key in ("resolution_px", "channels", "binning", "frames", "frame_rate_hz", "timeouts"):
        if key in cam:
            lines.append(f"  {key:<22} {cam[key]}")
    det = report["detection"]
    lines.append(f"{'detection':<24} {'target found' if det['found'] else 'NO TARGET'}")
    keys = ("valid_frames", "rejected", "points", "points_without_features", "reason", "s")
    for key in (*keys, "a_m2", "a_star_m2", "roll_pitch_deg"):
        if key in det:
            lines.append(f"  {key:<22} {det[key]}")
    lines.append(f"{'result':<24} {'OK' if report['ok'] else 'NOT OK'}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Run ``companion check``; returns the exit status."""
    args = parse_tool_args(_parser(), argv)
    if isinstance(args, int):
        return args
    bad_duration = args.duration is not None and args.duration <= 0
    if not 0 <= args.instance <= 200 or bad_duration or args.timeout <= 0:
        print(
            "companion check: --instance in 0..200, --duration and --timeout > 0", file=sys.stderr
        )
        return 2
    from companion.profile import load_profile

    try:
        profile = load_profile(args.profile)
        report = asyncio.run(run_check(profile, args.instance, args.duration, args.timeout))
    except ProfileError as exc:
        print(f"companion check: {args.profile}: {exc}", file=sys.stderr)
        return 2
    print(format_report(report))
    print(json.dumps(report, default=float))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
