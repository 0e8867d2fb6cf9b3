"""Draw docs/img/architecture.svg: the pipeline from frame to setpoint, and the two worlds.

    .venv/bin/python scripts/draw_architecture.py [--out docs/img/architecture.svg]

Drawn by a script so that the figure changes with a diff, not by hand; the output is
reproducible byte for byte (no date, fixed ids), so an unchanged figure leaves git clean.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

ROOT = Path(__file__).resolve().parent.parent
WORLD, BELIEF, WIRE = "#e8eef7", "#eef6e8", "#fff4d6"

# (x, y) of each box's centre, its label and fill; the page is 16 x 9 units.
BOXES: dict[str, tuple[float, float, str, str]] = {
    "physics": (2.0, 7.4, "vehicle physics\nRK4 250 Hz, wind", WORLD),
    "estimator": (2.0, 5.6, "estimator\nthe truth + EKF errors", WORLD),
    "autopilot": (2.0, 3.8, "autopilot\nPX4 or ArduCopter loops", WORLD),
    "camera": (2.0, 2.0, "camera\nrenders the truth", WORLD),
    "truth": (2.0, 0.5, "truth log", WORLD),
    "mavlink": (5.2, 4.7, "MAVLink\nUDP / TCP / serial", WIRE),
    "frames": (5.2, 2.0, "frames\nUDP or video", WIRE),
    "link": (8.4, 4.7, "link\nautopilot clock,\nattitude history", BELIEF),
    "vision": (8.4, 2.0, "vision worker\ndetect, moments s\nat capture time", BELIEF),
    "servo": (11.4, 2.0, "servo step\ns to now, velocity aid,\ndisturbance, W = v + T a", BELIEF),
    "nmpc": (14.2, 2.0, "NMPC worker\nsolve within 0.9 delta;\nprepare the next", BELIEF),
    "setpoint": (14.2, 4.7, "setpoint\nattitude or velocity,\nre-sent at 20 Hz", BELIEF),
    "supervisor": (11.4, 6.5, "supervisor\narm, servo, hold,\nhand back", BELIEF),
    "judge": (8.4, 0.5, "judge\ntruth log + flight log", WIRE),
}
# (from, to, bend): a bend routes an arrow around the boxes between its ends.
ARROWS = [
    ("physics", "estimator"),
    ("estimator", "autopilot"),
    ("physics", "camera"),
    ("autopilot", "mavlink"),
    ("mavlink", "autopilot"),
    ("camera", "frames"),
    ("mavlink", "link"),
    ("frames", "vision"),
    ("link", "vision"),
    ("vision", "servo"),
    ("link", "servo"),
    ("servo", "nmpc"),
    ("nmpc", "setpoint"),
    ("supervisor", "setpoint"),
    ("servo", "supervisor"),
    ("setpoint", "link"),
    ("truth", "judge"),
]
W, H = 2.5, 1.2


def _edge(a: str, b: str) -> tuple[float, float]:
    """Where the line from box a's centre to box b's leaves box a (with a little room)."""
    (xa, ya), (xb, yb) = BOXES[a][:2], BOXES[b][:2]
    dx, dy = xb - xa, yb - ya
    t = min(W / 2 / abs(dx) if dx else float("inf"), H / 2 / abs(dy) if dy else float("inf"))
    t *= 1.08
    return xa + t * dx, ya + t * dy


def draw(out: Path) -> None:
    """Write the figure to ``out`` (SVG or PNG by its suffix)."""
    plt.rcParams["svg.hashsalt"] = "ibvs-architecture"
    fig, ax = plt.subplots(figsize=(16, 9))
    ax.set_xlim(0, 16)
    ax.set_ylim(-0.4, 9)
    ax.axis("off")
    ax.add_patch(FancyBboxPatch((0.4, -0.2), 3.2, 8.6, "round,pad=0.1", fc="none", ec="#5577aa"))
    ax.add_patch(FancyBboxPatch((6.9, 1.25), 8.9, 7.15, "round,pad=0.1", fc="none", ec="#669955"))
    ax.text(2.0, 8.55, "the SITL: the world", ha="center", fontsize=13, weight="bold")
    ax.text(11.4, 8.55, "the companion: its belief", ha="center", fontsize=13, weight="bold")
    ax.text(11.4, 8.1, "no shared code: only MAVLink and frames cross", ha="center", fontsize=10)
    for x, y, label, colour in BOXES.values():
        box = FancyBboxPatch((x - W / 2, y - H / 2), W, H, "round,pad=0.05", fc=colour, ec="k")
        ax.add_patch(box)
        ax.text(x, y, label, ha="center", va="center", fontsize=9)
    for a, b in ARROWS:
        # Two arrows between the same boxes (autopilot <-> MAVLink) are bent apart; the
        # physics' arrow to the camera goes around the column's other boxes.
        bend = 0.2 if (b, a) in ARROWS else 0.0
        if (a, b) == ("physics", "camera"):
            start, end, bend = (0.75, 7.0), (0.75, 2.4), 0.08
        else:
            start, end = _edge(a, b), _edge(b, a)
        ax.add_patch(
            FancyArrowPatch(
                start,
                end,
                arrowstyle="-|>",
                mutation_scale=14,
                connectionstyle=f"arc3,rad={bend}",
                shrinkA=0,
                shrinkB=0,
                color="#333333",
            )
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", metadata={"Date": None} if out.suffix == ".svg" else {})
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "architecture.svg")
    draw(parser.parse_args().out)


if __name__ == "__main__":
    main()
