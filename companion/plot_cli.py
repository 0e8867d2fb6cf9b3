"""``companion plot LOG --out DIR [--truth CSV] [--profile P]``: the paper's figures of a flight.

``LOG`` is a flight log of ``companion run --log-dir`` (SITL or hardware). ``--truth`` adds the
SITL's ground-truth CSV for the 3-D path (otherwise the log's ``x y z`` columns are used when
present); ``--profile`` gives the camera, target and desired pose for the desired markers and
the bounds. Prints one line per figure and, as the last line, ``{"plots": [paths]}``.
Exit status: 0 written, 1 nothing to plot (the log never servoed), 2 bad arguments or files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from companion.schema import ProfileError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion plot", description="Write the paper-style figures of one flight log."
    )
    p.add_argument("log", type=Path, help="flight log (flight.csv of companion run --log-dir)")
    p.add_argument("--out", type=Path, required=True, help="directory for the PNG figures")
    p.add_argument("--truth", type=Path, help="SITL ground-truth CSV (t, x, y, z, ...)")
    p.add_argument("--profile", type=Path, help="profile: desired markers, target and bounds")
    return p


def main(argv: list[str]) -> int:
    """Run ``companion plot``; returns the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments, 0 on --help
        return int(exc.code or 0)
    for path in (args.log, args.truth):
        if path is not None and not path.is_file():
            print(f"companion plot: no such file '{path}'", file=sys.stderr)
            return 2
    from companion.plot import context_from_profile, summary_lines, write_plots

    ctx = None
    if args.profile is not None:
        try:
            ctx = context_from_profile(args.profile)
        except ProfileError as exc:
            print(f"companion plot: {args.profile}: {exc}", file=sys.stderr)
            return 2
    try:
        written = write_plots(args.log, args.out, args.truth, ctx)
    except ValueError as exc:
        print(f"companion plot: {exc}", file=sys.stderr)
        return 1
    except (OSError, KeyError) as exc:
        print(f"companion plot: cannot read the logs: {exc}", file=sys.stderr)
        return 2
    for line in summary_lines(written):
        print(line)
    print(json.dumps({"plots": [str(p.path) for p in written]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
