"""``companion`` command line: one entry point, one subcommand per job.

Each subcommand lives next to the code it drives and exposes ``main(argv) -> int``; this module
only dispatches, so ``companion --help`` stays cheap (no CasADi or OpenCV import).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.run_cli", "fly: servo the vehicle onto the target (the daemon)"),
    "features": ("companion.vision.features_cli", "detect the target and print s for one image"),
    "design": ("companion.control.design_cli", "offline robust-NMPC design (K, P, eps, L)"),
    "plot": ("companion.plot_cli", "paper-style figures (PNG) of a flight log"),
    "check": ("companion.check", "bench test of a rig: link, camera, detection; then exit"),
    "teach": ("companion.teach", "measure a* and s* at the pose the vehicle is held at"),
    "calibrate-lag": (
        "companion.calibrate_lag",
        "measure the attitude and thrust lags (servo.*_lag_s) in flight",
    ),
}


def parse_tool_args(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace | int:
    """A tool's options, with its log on stderr (``--verbose``: DEBUG, else WARNING); an int
    instead is the exit status to return at once (``--help``: 0, a bad option: 2)."""
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s companion %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    return args


def _usage() -> str:
    lines = ["usage: companion <command> [options]", "", "commands:"]
    lines += [f"  {name:<14} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    lines.append("\n`companion <command> --help` describes each command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``companion <command> ...``; returns the process exit code."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"companion: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest))


if __name__ == "__main__":
    sys.exit(main())
