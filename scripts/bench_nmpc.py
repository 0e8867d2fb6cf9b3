#!/usr/bin/env python3
"""Benchmark of the robust NMPC solvers on a closed-loop trajectory (issue 4, item 3 and 6).

Every configuration solves the *same* states: the numpy "true" plant (|w|_2 <= w_bar, four
seeds x 150 steps of 0.1 s from the paper's s(0)) is driven by the reference, CasADi Opti +
IPOPT at its default options (the paper's set-up), and at each step every configuration solves
from the measured state with its own warm start, interleaved in one process. Dual mode is off
here so that every step is a solve (600 per configuration). Times are wall times of the whole
``RobustNMPC.solve`` call (Python included), with the garbage collector paused.

Prints a table per section and, as its last line, one JSON object for the default
configuration at N = 4: median_ms, p99_ms, max_ms, ipopt_median_ms (the reference),
speedup_vs_ipopt, max_du_vs_ipopt, p99_ms_n20.

Usage: PYTHONPATH=. .venv/bin/python scripts/bench_nmpc.py [--seeds 4] [--steps 150]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.control import closed_loop as cl  # noqa: E402
from companion.control import design as design_mod  # noqa: E402
from companion.control import visibility as vis  # noqa: E402
from companion.control.config import ControlConfig, load_control_profile  # noqa: E402
from companion.control.nmpc import RobustNMPC, with_solver  # noqa: E402

PROFILE = ROOT / "config" / "sitl.yaml"


@dataclass
class Stats:
    name: str
    nmpc: RobustNMPC | None
    error: str = ""
    build_s: float = 0.0
    times: list[float] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    du: list[float] = field(default_factory=list)
    fallbacks: int = 0
    backup: int = 0

    def row(self, ref_median: float) -> str:
        if self.nmpc is None:
            return f"| {self.name:<40} | unavailable: {self.error[:70]} |"
        t = np.array(self.times) * 1e3
        med = float(np.median(t))
        return (
            f"| {self.name:<40} | {'yes' if self.nmpc.compiled else 'no':>3} | {len(t):>4} "
            f"| {med:8.3f} | {np.percentile(t, 99):8.3f} | {t.max():8.3f} "
            f"| {np.median(self.iters):4.0f} | {max(self.iters):4d} | {max(self.du):9.2e} "
            f"| {self.fallbacks:3d} | {self.backup:3d} | {ref_median / med:7.1f} |"
        )

    def summary(self) -> dict[str, float]:
        t = np.array(self.times) * 1e3
        return {
            "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()),
            "max_du": float(max(self.du)),
        }


HEADER = (
    "| configuration                            | jit |    n | median ms|   p99 ms|   max ms "
    "| it50 | itmx | max|du-u_ref| | fb | bkp | speedup |\n"
    "|------------------------------------------|-----|------|----------|---------|----------"
    "|------|------|-----------|-----|-----|---------|"
)


def build(name: str, config: ControlConfig, design: design_mod.Design) -> Stats:
    t0 = time.perf_counter()
    try:
        nmpc = RobustNMPC(config, design)
    except Exception as exc:  # a plugin that cannot build this problem is a result too
        return Stats(name, None, error=f"{type(exc).__name__}: {exc}".replace("\n", " "))
    return Stats(name, nmpc, build_s=time.perf_counter() - t0)


def run_interleaved(
    ref: Stats, others: list[Stats], config: ControlConfig, seeds: int, steps: int
) -> None:
    """Drive the plant with ``ref``; every other configuration solves the same states."""
    live = [s for s in others if s.nmpc is not None]
    turn = [0]
    gc.disable()
    try:
        for seed in range(seeds):
            for s in [ref, *live]:
                s.nmpc.reset()

            def controller(x: np.ndarray, t: float):
                r = ref.nmpc.solve(x, t)
                ref.times.append(r.solve_time_s)
                ref.iters.append(r.iterations)
                ref.du.append(0.0)
                ref.fallbacks += r.used_fallback
                # Rotate the order each step: no configuration always runs on a cold cache.
                turn[0] += 1
                k = turn[0] % max(len(live), 1)
                for s in live[k:] + live[:k]:
                    o = s.nmpc.solve(x, t)
                    s.times.append(o.solve_time_s)
                    s.iters.append(o.iterations)
                    s.du.append(float(np.max(np.abs(o.u - r.u))))
                    s.fallbacks += o.used_fallback
                    s.backup += bool(s.nmpc.backup) and o.solver == s.nmpc.backup.label
                return r

            cl.simulate(
                controller,
                cl.PAPER_S0,
                steps=steps,
                delta_s=config.delta_s,
                z_star=1.0,
                x_max=config.bounds.x_max,
                disturbance=cl.random_ball(config.w_bar, seed, hold_s=0.05),
            )
    finally:
        gc.enable()


def section(title: str, ref: Stats, others: list[Stats]) -> None:
    ref_med = float(np.median(ref.times)) * 1e3
    print(f"\n## {title}\n")
    print(HEADER)
    for s in [ref, *others]:
        print(s.row(ref_med))


def paper_problem(control: ControlConfig, n: int) -> ControlConfig:
    c = dataclasses.replace(
        control,
        visibility=dataclasses.replace(control.visibility, enabled=False),
        dual_mode=False,
        horizon_s=round(n * control.delta_s, 10),
    )
    return with_solver(c, method="sqpmethod", qpsol="qrqp", backup_qpsol="qpoases", jit=True)


def visibility_margins(control: ControlConfig, design: design_mod.Design) -> dict[str, float]:
    """Worst distance (px) of a target point outside the real image, nominal closed loop from
    the paper's start, with and without the real-image constraint (profile's dual mode)."""
    cam = control.visibility.camera
    geom = vis.image_geometry(cam, 0.0, 0.0)
    out = {}
    for on in (True, False):
        c = dataclasses.replace(
            control, visibility=dataclasses.replace(control.visibility, enabled=on)
        )
        nmpc = RobustNMPC(c, design)
        run = cl.simulate(
            nmpc.solve,
            cl.PAPER_S0,
            steps=60,
            delta_s=c.delta_s,
            z_star=1.0,
            x_max=c.bounds.x_max,
            geometry=geom,
            sensor_px=cam.sensor_px,
        )
        out["with" if on else "without"] = float(run.worst_px.max())
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    control, desired = load_control_profile(PROFILE)
    z_star = desired.height_m

    # ---------------------------------------------------------------- N = 4, every solver
    base = paper_problem(control, 4)
    design4 = design_mod.design(base, z_star)
    ref = build(
        "opti + ipopt defaults (reference)",
        with_solver(base, method="opti_ipopt", jit=False),
        design4,
    )
    configs = [
        ("DEFAULT sqpmethod/qrqp (+qpoases backup)", {}),
        ("sqpmethod/qrqp, no jit", {"jit": False}),
        ("sqpmethod/qrqp, no backup", {"backup_qpsol": "none"}),
        ("sqpmethod/qpoases", {"qpsol": "qpoases"}),
        ("sqpmethod/hpipm, no backup", {"qpsol": "hpipm", "backup_qpsol": "none"}),
        ("ipopt tuned, no jit", {"method": "ipopt", "jit": False}),
        ("ipopt tuned, jit", {"method": "ipopt"}),
        ("fatrop, jit", {"method": "fatrop"}),
        ("RTI: sqpmethod/qrqp 1 iteration", {"rti": True, "backup_qpsol": "none"}),
    ]
    others = [build(name, with_solver(base, **kw), design4) for name, kw in configs]
    run_interleaved(ref, others, base, args.seeds, args.steps)
    section(
        f"N = 4 (T = 0.4 s), {args.seeds} seeds x {args.steps} steps, paper problem", ref, others
    )
    default4 = others[0].summary()
    ref4 = float(np.median(ref.times)) * 1e3

    # ---------------------------------------------------------------- N = 10, 20
    p99_n20 = float("nan")
    for n in (10, 20):
        cfg = paper_problem(control, n)
        d = design_mod.design(cfg, z_star)
        ref_n = build(
            f"opti + ipopt defaults, N={n}", with_solver(cfg, method="opti_ipopt", jit=False), d
        )
        oth = [
            build(f"DEFAULT sqpmethod/qrqp, N={n}", cfg, d),
            build(
                f"sqpmethod/hpipm, no backup, N={n}",
                with_solver(cfg, qpsol="hpipm", backup_qpsol="none"),
                d,
            ),
            build(f"ipopt tuned jit, N={n}", with_solver(cfg, method="ipopt"), d),
        ]
        run_interleaved(ref_n, oth, cfg, args.seeds, args.steps)
        section(f"N = {n} (T = {n * cfg.delta_s:.1f} s)", ref_n, oth)
        if n == 20:
            p99_n20 = oth[0].summary()["p99_ms"]

    # ---------------------------------------------------------------- real-image visibility
    vis_base = dataclasses.replace(control, dual_mode=False)
    vis_ref = build(
        "opti + ipopt defaults, visibility",
        with_solver(vis_base, method="opti_ipopt", jit=False),
        design4,
    )
    vis_others = [
        build("PROFILE sqpmethod/qpoases, visibility", vis_base, design4),
        build("sqpmethod/qrqp+qpoases, visibility", with_solver(vis_base, qpsol="qrqp"), design4),
        build("ipopt tuned jit, visibility", with_solver(vis_base, method="ipopt"), design4),
    ]
    run_interleaved(vis_ref, vis_others, vis_base, args.seeds, args.steps)
    section("N = 4 with the real-image constraint (SITL profile)", vis_ref, vis_others)
    margins = visibility_margins(control, design4)
    print(
        "\nWorst target point outside the real image (px, < 0 = inside), nominal closed loop "
        f"from the paper's start: with the constraint {margins['with']:.1f}, "
        f"without {margins['without']:.1f}."
    )

    result = {
        "median_ms": round(default4["median_ms"], 4),
        "p99_ms": round(default4["p99_ms"], 4),
        "max_ms": round(default4["max_ms"], 4),
        "ipopt_median_ms": round(ref4, 4),
        "speedup_vs_ipopt": round(ref4 / default4["median_ms"], 1),
        "max_du_vs_ipopt": float(f"{default4['max_du']:.3g}"),
        "p99_ms_n20": round(p99_n20, 4),
    }
    print()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
