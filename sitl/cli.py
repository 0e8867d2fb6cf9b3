"""``sitl`` command line: run the simulated vehicle until interrupted (or for --duration).

``sitl camera ...`` is a second command: the SITL's camera for another simulator
(:mod:`sitl.follow.cli`, docs/camera-follow.md).

Exit codes: 0 after a clean stop (SIGINT/SIGTERM or --duration), 2 for a bad profile or option,
1 when the vehicle cannot start (a port already in use, a camera stream that cannot open).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Any

import yaml

from sitl.autopilot.personality import AUTOPILOTS
from sitl.config import SitlConfig, load_sitl_config
from sitl.schema import ProfileError, build
from sitl.sim import RunOptions, Simulation

log = logging.getLogger("sitl")


def read_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file.

    The file holds 64 hex digits, or 32 raw bytes, or a passphrase whose SHA-256 is the key
    (as MAVProxy's ``signing setup PASSPHRASE`` derives it).
    """
    raw = path.read_bytes()
    text = raw.decode(errors="ignore").strip()
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    if len(raw) == 32:
        return raw
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


def apply_overrides(doc: dict[str, Any], overrides: list[str]) -> None:
    """``--set camera.latency_s=0.05``: set a key of the ``sitl`` section (YAML value)."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ProfileError(item, "--set needs KEY=VALUE")
        node = doc.setdefault("sitl", {})
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ProfileError(f"sitl.{key}", f"'{part}' is not a section")
            node = nxt
        node[parts[-1]] = yaml.safe_load(value)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl",
        description=__doc__.splitlines()[0],
        epilog="sitl camera --help: the SITL's camera following another simulator's truth",
    )
    p.add_argument("--profile", required=True, type=Path, help="YAML profile with a sitl: section")
    p.add_argument("--scenario", default="ground", help="initial condition from the profile")
    p.add_argument(
        "--speed", type=float, default=1.0, help="x real time (inf: as fast as possible)"
    )
    p.add_argument(
        "--instance",
        type=int,
        default=0,
        help="offset added to ports (not the GCS's 14550) and system id",
    )
    p.add_argument("--truth-log", type=Path, help="write the ground-truth CSV here")
    p.add_argument("--truth-rate", type=float, default=50.0, help="truth log rows per sim second")
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing: drop unsigned input")
    p.add_argument("--no-camera", action="store_true", help="do not render or stream frames")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the sitl: section, e.g. camera.latency_s=0.05",
    )
    p.add_argument(
        "--autopilot",
        choices=AUTOPILOTS,
        default="px4",
        help="autopilot personality: px4, or ardupilot (ArduCopter modes, GUIDED semantics)",
    )
    p.add_argument(
        "--tcp-port",
        type=int,
        metavar="PORT",
        help="also serve the API link as a MAVLink stream on this TCP port (+ --instance),"
        " as ArduPilot SITL serves SERIAL0 on 5760; 0: a free port (see the ready line)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def load_config(path: Path, overrides: list[str]) -> SitlConfig:
    if not overrides:
        return load_sitl_config(path)
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ProfileError("<file>", f"cannot read {path}: {exc}") from None
    apply_overrides(doc, overrides)
    return build(SitlConfig, doc.get("sitl"), "sitl")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["camera"]:
        from sitl.follow.cli import main as camera_main

        return camera_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s sitl %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    if not (args.speed > 0 or math.isinf(args.speed)):
        print("sitl: --speed must be > 0 (or inf)", file=sys.stderr)
        return 2
    if not 0 <= args.instance <= 200:
        print("sitl: --instance must be in 0..200", file=sys.stderr)
        return 2
    tcp = args.tcp_port
    if tcp is not None and tcp != 0 and not 0 < tcp + args.instance < 65536:
        print("sitl: --tcp-port (+ --instance) must be a port in 1..65535, or 0", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.profile, args.set)
        key = read_signing_key(args.signing_key) if args.signing_key else None
    except ProfileError as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    opts = RunOptions(
        scenario=args.scenario,
        speed=args.speed,
        instance=args.instance,
        camera=not args.no_camera,
        truth_log=args.truth_log,
        truth_rate_hz=args.truth_rate,
        signing_key=key,
        duration_s=args.duration,
        autopilot=args.autopilot,
        tcp_port=args.tcp_port,
    )
    try:
        sim = Simulation(cfg, opts)
    except ProfileError as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    except KeyError as exc:
        print(f"sitl: {exc.args[0]}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as exc:
        print(f"sitl: cannot start: {exc}", file=sys.stderr)
        return 1

    def _stop(signum: int, _frame: Any) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        sim.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    assert sim.endpoint is not None
    api, gcs = sim.endpoint.links[:2]
    ready = {
        "event": "ready",
        "system_id": sim.endpoint.system_id,
        "scenario": args.scenario,
        "speed": args.speed,
        "api": f"udp {api.local_port} -> {api.remote[0]}:{api.remote[1]}",
        "gcs": f"udp {gcs.local_port} -> {gcs.remote[0]}:{gcs.remote[1]}",
        "frames": (
            f"udp {cfg.camera.frame_host}:{cfg.camera.frame_port + args.instance}"
            if opts.camera
            else None
        ),
        "display": (
            f"udp {sim.endpoint.display.local_port} -> "
            f"{sim.endpoint.display.remote[0]}:{sim.endpoint.display.remote[1]}"
            if sim.endpoint.display is not None
            else None
        ),
        "signing": key is not None,
        "autopilot": args.autopilot,
        "tcp": None if sim.endpoint.tcp is None else f"tcp 0.0.0.0:{sim.endpoint.tcp.local_port}",
    }
    print(json.dumps(ready), flush=True)
    try:
        sim.run()
    finally:
        sim.close()
    rtf = sim.t / sim.wall_elapsed if sim.wall_elapsed > 0 else float("inf")
    summary = {"event": "stopped", "sim_time_s": round(sim.t, 3), "real_time_factor": round(rtf, 2)}
    summary.update(sim.endpoint.counters())
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
