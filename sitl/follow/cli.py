"""``sitl camera``: the SITL's camera for another simulator (PX4 SIH, ArduPilot SITL).

Follows the simulator's ground truth over MAVLink, renders the profile's camera and target
from it and streams the frames as the SITL does; writes the SITL's truth log. See
docs/camera-follow.md. Exit codes: 0 after SIGINT/SIGTERM, 2 for a bad profile or option (the
message names it), 1 when it cannot start (a port in use, an MPEG-TS writer that cannot open).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Any

from sitl.follow.follower import CameraFollower, FollowOptions
from sitl.follow.link import LinkUrl, parse_link_url
from sitl.follow.source import SOURCES
from sitl.follow.truth import Geodetic
from sitl.schema import ProfileError

log = logging.getLogger("sitl.camera")


class OptionError(ValueError):
    """A command-line value is wrong: ``option`` names it."""

    def __init__(self, option: str, reason: str) -> None:
        super().__init__(f"{option}: {reason}")


def _numbers(option: str, text: str, count: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise OptionError(option, f"'{text}' is not {what}")
    return values


def parse_origin(text: str) -> Geodetic:
    """``LAT,LON,ALT`` (deg, deg, m AMSL) -> Geodetic; OptionError naming --origin."""
    lat, lon, alt = _numbers("--origin", text, 3, "LAT,LON,ALT (deg, deg, m AMSL)")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise OptionError("--origin", f"latitude {lat} or longitude {lon} out of range")
    return Geodetic(lat, lon, alt)


def parse_target_ned(text: str) -> tuple[float, float]:
    north, east = _numbers("--target-ned", text, 2, "N,E (m)")
    return north, east


def _url(option: str, text: str | None, instance: int) -> LinkUrl | None:
    if text is None:
        return None
    try:
        return parse_link_url(text).with_port_offset(instance)
    except ValueError as exc:
        raise OptionError(option, str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl camera", description=__doc__.splitlines()[0])
    p.add_argument("--profile", required=True, type=Path, help="YAML profile with a sitl: section")
    p.add_argument(
        "--follow",
        required=True,
        metavar="URL",
        help="link carrying the truth: udpin://HOST:PORT (listen) or udpout://HOST:PORT",
    )
    p.add_argument(
        "--source",
        required=True,
        choices=SOURCES,
        help="px4_sih: HIL_STATE_QUATERNION (PX4 SIH's display link); sim_state: SIM_STATE, "
        "requested with SET_MESSAGE_INTERVAL (ArduPilot SITL)",
    )
    p.add_argument(
        "--status",
        metavar="URL",
        help="second link for HEARTBEAT / EXTENDED_SYS_STATE (the truth log's mode columns), "
        "e.g. PX4's GCS link udpin://0.0.0.0:14550",
    )
    p.add_argument("--target-ned", default="0,0", metavar="N,E", help="target offset (m, NED)")
    p.add_argument(
        "--origin",
        metavar="LAT,LON,ALT",
        help="local NED origin (deg, deg, m AMSL); default: the first truth sample's position",
    )
    p.add_argument("--truth-log", type=Path, help="write the ground-truth CSV here")
    p.add_argument(
        "--instance",
        type=int,
        default=0,
        help="added to the frame ports and to the --follow / --status ports",
    )
    p.add_argument(
        "--sample-rate",
        type=float,
        default=50.0,
        metavar="HZ",
        help="rate asked for SIM_STATE and ATTITUDE (sim_state; PX4 SIH's rate is its own)",
    )
    p.add_argument(
        "--truth-timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="local seconds without truth before it is reported lost",
    )
    p.add_argument(
        "--max-gap",
        type=float,
        default=0.25,
        metavar="S",
        help="longest gap (autopilot s) between truth samples a frame is interpolated across",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the sitl: section, e.g. camera.frame_port=5601",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def options_from(args: argparse.Namespace) -> FollowOptions:
    """The follower's options from the parsed command line; OptionError naming a bad one."""
    if not 0 <= args.instance <= 200:
        raise OptionError("--instance", "must be in 0..200")
    for option, value in (
        ("--sample-rate", args.sample_rate),
        ("--truth-timeout", args.truth_timeout),
        ("--max-gap", args.max_gap),
    ):
        if not (math.isfinite(value) and value > 0):
            raise OptionError(option, f"must be > 0, got {value}")
    follow = _url("--follow", args.follow, args.instance)
    assert follow is not None
    return FollowOptions(
        source=args.source,
        follow=follow,
        status=_url("--status", args.status, args.instance),
        instance=args.instance,
        origin=parse_origin(args.origin) if args.origin else None,
        target_ned=parse_target_ned(args.target_ned),
        truth_log=args.truth_log,
        sample_rate_hz=args.sample_rate,
        truth_timeout_s=args.truth_timeout,
        max_gap_s=args.max_gap,
    )


def _print(doc: dict[str, Any]) -> None:
    print(json.dumps(doc), flush=True)


def main(argv: list[str] | None = None) -> int:
    from sitl.cli import load_config  # the sitl command's profile loading, --set included

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s sitl-camera %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        opts = options_from(args)
        cfg = load_config(args.profile, args.set)
    except (OptionError, ProfileError) as exc:
        print(f"sitl camera: {exc}", file=sys.stderr)
        return 2
    try:
        follower = CameraFollower(cfg, opts, _print)
    except ValueError as exc:  # a frame port + instance that is not a port
        print(f"sitl camera: {exc}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as exc:
        print(f"sitl camera: cannot start: {exc}", file=sys.stderr)
        return 1

    def _stop(signum: int, _frame: Any) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        follower.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    assert follower.streamer is not None
    host, port = follower.streamer.destination
    _print(
        {
            "event": "ready",
            "source": opts.source,
            "follow": str(opts.follow),
            "status": str(opts.status) if opts.status is not None else None,
            "frames": f"udp {host}:{port}",
            "mpegts": follower.mpegts.url if follower.mpegts is not None else None,
            "frame_rate_hz": cfg.camera.frame_rate_hz,
            "origin": None if opts.origin is None else [
                opts.origin.lat_deg, opts.origin.lon_deg, opts.origin.alt_m
            ],
            "target_points_ned": follower.target_points.tolist(),
        }
    )  # fmt: skip
    try:
        follower.run()
    finally:
        follower.close()
    _print(follower.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
