"""Paper-style figures of one SITL flight: a thin wrapper over :mod:`companion.plot`.

``write_plots(flight_csv, truth_csv, out_dir)`` writes the PNGs of ``companion plot`` for a
flight of the SITL profile (desired markers and bounds from ``config/sitl.yaml``; velocity.png
also draws the paper's 0.5 m/s the flight is judged against, beside the controller's 0.45) and
returns their paths. The command line is ``companion plot LOG --out DIR --truth CSV --profile P``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.plot import PlotContext, context_from_profile  # noqa: E402
from companion.plot import write_plots as _write_plots  # noqa: E402
from sitl.judge import V_MAX as JUDGED_V_MAX  # noqa: E402

PROFILE = ROOT / "config" / "sitl.yaml"


def demo_context(profile: Path = PROFILE) -> PlotContext:
    """The profile's plot context with the velocity bound the demo judges flights against."""
    return dataclasses.replace(context_from_profile(profile), v_judged=JUDGED_V_MAX)


def write_plots(
    flight_csv: Path, truth_csv: Path | None, out_dir: Path, profile: Path = PROFILE
) -> list[Path]:
    """The figures of one flight (see :func:`companion.plot.write_plots`); their paths (none
    when the companion never servoed)."""
    try:
        written = _write_plots(flight_csv, out_dir, truth_csv, demo_context(profile))
    except ValueError:
        return []
    return [p.path for p in written]
