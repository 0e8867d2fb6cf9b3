"""``companion teach --profile P [--instance N] [--out FILE] [--frames N]``: teach the desired pose.

While the vehicle is held at the pose the operator wants (by hand, propellers off, as the
paper's experiment did; or hovering there), this reads live frames and the attitude at each
frame's capture time, and measures there:
- ``a_star_m2``: a* = mu20 + mu02 of the points in the virtual image plane (m^2), the mean
  over the frames;
- ``s_star``: (s1, s2, s3, s4) at the taught pose with that a* (s3* = 1 on average; s4 raw,
  rad, which the feature model subtracts so that s4* = 0 there);
- the spread (standard deviation over the frames) of a, s, roll and pitch.

It writes them (YAML, or JSON when FILE ends in .json) with the number of frames, the time
(UTC and autopilot) and the profile's desired height, to ``--out``, else to the profile's
``desired.taught_file``, else to ``<profile>.taught.yaml`` next to the profile; the profile
picks the file up with ``desired: {taught_file: FILE}``. The last printed line is one JSON
object. Exit status: 0 written, 1 link, camera or target not found (or fewer valid frames
than asked within ``--timeout``; nothing written), 2 for a bad profile or option.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.cli import parse_tool_args
from companion.schema import ProfileError


@dataclasses.dataclass(frozen=True)
class TaughtMeasurement:
    """The statistics of the taught pose over ``frames`` frames (see the module docstring).

    ``a_star_m2`` and ``a_std_m2`` (m^2); ``s_star`` and ``s_std`` (s1..s3 dimensionless, s4
    rad); ``roll_pitch_rad`` and ``roll_pitch_std_rad`` of the attitude at capture time.
    """

    a_star_m2: float
    a_std_m2: float
    s_star: tuple[float, float, float, float]
    s_std: tuple[float, float, float, float]
    roll_pitch_rad: tuple[float, float]
    roll_pitch_std_rad: tuple[float, float]
    frames: int


def measure_taught(
    points_virtual_m: list[np.ndarray], roll_pitch_rad: list[tuple[float, float]], lambda_m: float
) -> TaughtMeasurement:
    """a*, s* and their spread from the (N, 2) virtual-plane points (m) of each frame."""
    from companion.vision.moments import image_moments, unwrap_s4

    if not points_virtual_m:
        raise ValueError("no frames to average")
    moments = np.array([image_moments(p) for p in points_virtual_m])  # u_g n_g mu20 mu02 mu11
    a = moments[:, 2] + moments[:, 3]
    a_star = float(np.mean(a))
    s3 = np.sqrt(a_star / a)
    s4, prev = [], None
    for m in moments:
        prev = unwrap_s4(0.5 * math.atan2(2.0 * m[4], m[2] - m[3]), prev)
        s4.append(prev)
    s = np.column_stack([s3 * moments[:, 0] / lambda_m, s3 * moments[:, 1] / lambda_m, s3, s4])
    rp = np.array(roll_pitch_rad, dtype=float).reshape(-1, 2)
    return TaughtMeasurement(
        a_star,
        float(np.std(a)),
        tuple(float(v) for v in s.mean(axis=0)),  # type: ignore[arg-type]
        tuple(float(v) for v in s.std(axis=0)),  # type: ignore[arg-type]
        (float(rp[:, 0].mean()), float(rp[:, 1].mean())),
        (float(rp[:, 0].std()), float(rp[:, 1].std())),
        len(points_virtual_m),
    )


def taught_document(
    m: TaughtMeasurement, profile: Any, autopilot_time_s: float | None, extra: dict[str, Any]
) -> dict[str, Any]:
    """The file's content: what :func:`companion.desired.load_taught` reads, and the context."""
    doc: dict[str, Any] = {
        "a_star_m2": m.a_star_m2,
        "s_star": list(m.s_star),
        "frames": m.frames,
        "spread": {
            "a_std_m2": m.a_std_m2,
            "a_std_relative": m.a_std_m2 / m.a_star_m2,
            "s_std": list(m.s_std),
            "roll_pitch_std_rad": list(m.roll_pitch_std_rad),
        },
        "roll_pitch_rad": list(m.roll_pitch_rad),
        "taught_at_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "autopilot_time_s": autopilot_time_s,
        "profile": str(profile.path),
        "desired_height_m": profile.desired.height_m,
    }
    doc["warnings"] = steadiness_warnings(m)
    doc.update(extra)
    return doc


MAX_A_SPREAD = 0.01  # relative std of a: more means the vehicle moved while teaching
MAX_TILT_SPREAD_RAD = math.radians(1.0)


def steadiness_warnings(m: TaughtMeasurement) -> list[str]:
    """Why the taught pose may not be one pose (the vehicle moved while it was measured)."""
    out = []
    if m.a_std_m2 > MAX_A_SPREAD * m.a_star_m2:
        out.append(f"a varied by {m.a_std_m2 / m.a_star_m2:.1%} (std): the height changed")
    if max(m.roll_pitch_std_rad) > MAX_TILT_SPREAD_RAD:
        deg = math.degrees(max(m.roll_pitch_std_rad))
        out.append(f"roll/pitch varied by {deg:.1f} deg (std): hold the vehicle steadier")
    return out


def default_out(profile: Any) -> Path:
    """Where the profile picks the taught pose up (see the module docstring)."""
    if profile.desired.taught_file is not None:
        return Path(profile.desired.taught_file)
    return Path(profile.path).with_suffix(".taught.yaml")


def taught_file_value(out: Path, profile_path: Path) -> str:
    """What ``desired.taught_file`` must say for the profile to find ``out``: relative paths
    there are relative to the profile's directory, so ``out`` relative to it when inside it,
    else absolute."""
    full = out.resolve()
    try:
        return str(full.relative_to(Path(profile_path).resolve().parent))
    except ValueError:
        return str(full)


def write_taught(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".json":
        path.write_text(json.dumps(doc, indent=1) + "\n")
    else:
        path.write_text(
            "# written by `companion teach`; loaded through desired.taught_file\n"
            + yaml.safe_dump(doc, sort_keys=False)
        )


async def run_teach(
    profile: Any, instance: int, frames: int, timeout_s: float
) -> tuple[dict[str, Any], TaughtMeasurement | None]:
    """Connect, collect ``frames`` valid frames; (report, measurement or None)."""
    from companion.link.config import with_instance
    from companion.link.errors import LinkError
    from companion.rig import CountingLink, collect_features, vision_for_instance
    from companion.vision.frame import FrameSourceError
    from companion.vision.pipeline import VisionPipeline
    from companion.vision.sources import make_frame_source

    vision = vision_for_instance(profile.vision, instance)
    # Measure with the geometric a* (a itself does not depend on it), not with an older
    # taught file, which may not even exist yet.
    desired = dataclasses.replace(profile.desired, taught_file=None)
    pipeline = VisionPipeline(profile.camera, profile.target, vision, desired)
    link = CountingLink(with_instance(profile.link, instance))
    link.add_attitude_sink(pipeline.history)
    report: dict[str, Any] = {"link": link.cfg.url, "camera": None, "frames_wanted": frames}
    try:
        try:
            await link.connect()
            await link.wait_healthy(timeout_s)
        except LinkError as exc:
            report["error"] = f"link: {exc}"
            return report, None

        def clock_us() -> int:
            now = link.autopilot_time_us()
            return int(now) if now is not None else 0

        source = make_frame_source(vision, profile.camera, clock_us)
        report["camera"] = getattr(source, "name", vision.source.kind)
        try:
            async with asyncio.timeout(timeout_s):
                await source.open()
        except (FrameSourceError, TimeoutError) as exc:
            report["error"] = f"camera: {exc or 'open timed out'}"
            return report, None
        try:
            got = await collect_features(source, pipeline, frames, timeout_s)
        finally:
            await source.close()
        report.update(
            frames_received=got.frames,
            frames_valid=len(got.results),
            rejected=dict(got.rejected),
            autopilot_time_s=(link.autopilot_time_us() or 0) / 1e6,
        )
        pos = link.state.position_ned
        if pos is not None:
            report["position_ned_m"] = [round(c, 4) for c in pos]
        att = link.state.attitude
        if att is not None:
            w, x, y, z = att.q
            report["yaw_rad"] = round(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)), 5)
    finally:
        await link.close()
    if len(got.results) < frames:
        report["error"] = (
            f"only {len(got.results)} of {frames} frames showed the target within {timeout_s:g} s"
        )
        return report, None
    results = got.results[:frames]
    m = measure_taught(
        [r.points_virtual_m for r in results],  # type: ignore[misc]
        [r.roll_pitch_rad or (0.0, 0.0) for r in results],
        pipeline.model.lambda_m,
    )
    return report, m


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion teach", description="Measure a* and s* at the pose the vehicle is held at."
    )
    p.add_argument("--profile", required=True, type=Path)
    p.add_argument("--instance", type=int, default=0, help="SITL instance: offsets ports, ids")
    p.add_argument("--out", type=Path, help="file to write (.yaml or .json); see the docs")
    p.add_argument("--frames", type=int, default=30, help="valid frames to average")
    p.add_argument("--timeout", type=float, default=30.0, help="wall seconds for the frames")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str]) -> int:
    """Run ``companion teach``; returns the exit status."""
    args = parse_tool_args(_parser(), argv)
    if isinstance(args, int):
        return args
    if not 0 <= args.instance <= 200 or args.frames < 1 or args.timeout <= 0:
        print(
            "companion teach: --instance in 0..200, --frames >= 1, --timeout > 0", file=sys.stderr
        )
        return 2
    from companion.profile import load_profile

    try:
        profile = load_profile(args.profile, read_taught=False)  # it writes the taught pose
        report, m = asyncio.run(run_teach(profile, args.instance, args.frames, args.timeout))
    except ProfileError as exc:
        print(f"companion teach: {args.profile}: {exc}", file=sys.stderr)
        return 2
    if m is None:
        print(f"companion teach: {report.get('error')}", file=sys.stderr)
        print(json.dumps({"ok": False, **report}))
        return 1
    out = args.out if args.out is not None else default_out(profile)
    extra = {k: report[k] for k in ("position_ned_m", "yaw_rad") if k in report}
    doc = taught_document(m, profile, report.get("autopilot_time_s"), extra)
    write_taught(out, doc)
    print(f"taught pose from {m.frames} frames ({report['frames_received']} received)")
    print(f"{'quantity':<14} {'mean':>14} {'std':>12}")
    print(f"{'a* (m^2)':<14} {m.a_star_m2:>14.6e} {m.a_std_m2:>12.3e}")
    for i, (v, sd) in enumerate(zip(m.s_star, m.s_std, strict=True)):
        print(f"{'s' + str(i + 1) + '*':<14} {v:>14.6f} {sd:>12.2e}")
    for name, v, sd in zip(
        ("roll (rad)", "pitch (rad)"), m.roll_pitch_rad, m.roll_pitch_std_rad, strict=True
    ):
        print(f"{name:<14} {v:>14.6f} {sd:>12.2e}")
    for warning in steadiness_warnings(m):
        print(f"warning: {warning}")
    print(f"wrote {out}")
    if profile.desired.taught_file is None or Path(profile.desired.taught_file) != out.resolve():
        value = taught_file_value(out, profile.path)
        print(f"to fly it: set `desired: taught_file: {value}` in {profile.path}")
    print(json.dumps({"ok": True, "out": str(out), **doc}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
