#!/usr/bin/env python3
"""Operator tools: cost of ``companion plot`` on a recorded flight, wall time of ``companion
check``, and what ``companion teach`` measures at the SITL's desired pose (real-time SITL).

Starts the SITL on the ``desired`` scenario (hovering at rest at (0, 0, -1) m, yaw 0) at real
time, runs check once and teach with several frame counts, each in-process as the commands
do. Last line: one JSON object (``plot_s``, ``check_wall_s``, ``check_ok``, ``teach``: per
frame count ``wall_s``, ``a_star_rel_error``, ``a_std_rel``, ``s_std_max``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import PROFILE, ROOT, free_instance

from companion.check import main as check_main
from companion.plot import context_from_profile, write_plots
from companion.teach import main as teach_main

A_STAR = 3.2144e-6  # docs/model.md section 3
DATA = ROOT / "tests" / "tools" / "data"


def _quiet(fn, argv: list[str]) -> tuple[int, dict]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = fn(argv)
    return code, json.loads(buf.getvalue().strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[5, 30, 100])
    args = ap.parse_args()
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ctx = context_from_profile(PROFILE)
        write_plots(DATA / "paper_flight.csv", Path(tmp) / "plots", DATA / "paper_truth.csv", ctx)
        out["plot_s"] = round(time.perf_counter() - t0, 3)

        n = free_instance()
        cmd = [sys.executable, "-m", "sitl", "--profile", str(PROFILE), "--scenario", "desired"]
        cmd += ["--speed", "1", "--instance", str(n)]
        sitl = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert sitl.stdout is not None
            for line in sitl.stdout:  # wait for the ready line
                if '"ready"' in line:
                    break
            t0 = time.perf_counter()
            code, rep = _quiet(check_main, ["--profile", str(PROFILE), "--instance", str(n)])
            out["check_wall_s"] = round(time.perf_counter() - t0, 3)
            out["check_ok"] = code == 0 and rep["ok"]
            out["check_sampled_s"] = rep["link"].get("sampled_s")
            teach = {}
            for frames in args.frames:
                dest = Path(tmp) / f"taught_{frames}.yaml"
                argv = ["--profile", str(PROFILE), "--instance", str(n), "--out", str(dest)]
                t0 = time.perf_counter()
                code, doc = _quiet(teach_main, [*argv, "--frames", str(frames), "--timeout", "60"])
                wall = time.perf_counter() - t0
                if code != 0:
                    teach[frames] = {"error": doc.get("error")}
                    continue
                teach[frames] = {
                    "wall_s": round(wall, 3),
                    "a_star_rel_error": doc["a_star_m2"] / A_STAR - 1,
                    "a_std_rel": doc["spread"]["a_std_relative"],
                    "s_std_max": max(doc["spread"]["s_std"]),
                }
            out["teach"] = teach
        finally:
            sitl.terminate()
            sitl.wait(10)
    print(f"{'measure':<34} value")
    print(f"{'plot (6 PNGs, recorded flight) s':<34} {out['plot_s']:.3f}")
    sampled = f"check wall s ({out['check_sampled_s']} s sampling)"
    print(f"{sampled:<34} {out['check_wall_s']:.3f}  ok={out['check_ok']}")
    print(
        f"{'teach frames':>12} {'wall s':>8} {'a*/a*_geom - 1':>15} "
        f"{'std(a)/a*':>10} {'max std(s)':>11}"
    )
    for frames, r in out["teach"].items():
        if "error" in r:
            print(f"{frames:>12} error: {r['error']}")
            continue
        print(
            f"{frames:>12} {r['wall_s']:>8.2f} {r['a_star_rel_error']:>15.2e} "
            f"{r['a_std_rel']:>10.2e} {r['s_std_max']:>11.2e}"
        )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
