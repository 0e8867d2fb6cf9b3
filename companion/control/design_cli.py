"""``companion design --profile P [--out FILE]``: the offline design, its report and its file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.control import design as design_mod
from companion.control.config import load_control_profile
from companion.schema import ProfileError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion design",
        description="Compute K, P, eps, L and the tightening margins of the robust NMPC for a "
        "profile, print the report and write the design file the controller loads.",
    )
    p.add_argument("--profile", required=True, help="YAML profile with a control: section")
    p.add_argument("--out", help="design file to write (default: control.design_file)")
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit with status 3 if a sufficient condition (12a-c, 15) does not hold",
    )
    return p


def main(argv: list[str]) -> int:
    """Run the design; returns 0 on success, 2 on a bad profile, 3 with --strict and a failed
    condition."""
    args = _parser().parse_args(argv)
    try:
        control, desired = load_control_profile(args.profile)
    except (OSError, ProfileError) as exc:
        print(f"companion design: {exc}", file=sys.stderr)
        return 2
    d = design_mod.design(control, desired.height_m)
    out = Path(args.out) if args.out else Path(control.design_file)
    design_mod.save(d, out)
    print(design_mod.report(d, control))
    print(f"\nwrote {out}")
    if args.strict and not all(c.holds for c in d.conditions):
        return 3
    return 0
