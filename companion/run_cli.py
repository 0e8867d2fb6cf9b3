"""``companion run --profile P [--instance N] [--log-dir DIR]``: the servo daemon.

Exit codes: 0 when the supervisor finished normally (or after SIGINT/SIGTERM, having held and
handed the vehicle back, or at once when the link had not connected yet), 1 when something
failed at run time (link, camera, a refused command), 2 for a bad profile or option (the
message names the key).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from companion.schema import ProfileError

SWITCH_INTERVAL_S = 5e-4


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="companion run", description=__doc__.splitlines()[0])
    p.add_argument("--profile", required=True, type=Path)
    p.add_argument("--instance", type=int, default=0, help="SITL instance: offsets ports, ids")
    p.add_argument("--log-dir", type=Path, help="flight log, .tlog and summary go here")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s companion %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    from companion.profile import load_profile

    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    if not 0 <= args.instance <= 200:
        print("companion: --instance must be in 0..200", file=sys.stderr)
        return 2
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
    from companion.daemon import run_companion

    # The frame pipeline and the solver run in worker threads while the event loop parses
    # telemetry: with CPython's default 5 ms GIL switch interval a worker that wants the GIL
    # back can wait that long, several times per frame. 0.5 ms bounds each wait.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        return asyncio.run(run_companion(profile, args.instance, args.log_dir))
    except ProfileError as exc:  # raised building the link or the pipeline: nothing started
        print(f"companion: {exc}", file=sys.stderr)
        return 2
