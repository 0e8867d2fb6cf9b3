#!/usr/bin/env python3
"""Benchmark of the robust NMPC solvers on a closed-loop trajectory (issues 4 and 5).

Every configuration solves the *same* states: the numpy "true" plant (|w|_2 <= w_bar, four
seeds x 150 steps of 0.1 s from the paper's s(0)) is driven by the reference, CasADi Opti +
IPOPT at its default options (the paper's set-up), and at each step every configuration solves
from the measured state with its own warm start, interleaved in one process (a busy machine
slows every configuration alike, and no solver runs on a cache its own last call warmed, as in
flight). Dual mode is off here so that every step is a solve (600 per configuration). Times
are wall times of the whole ``RobustNMPC.solve`` call (Python included), with the garbage
collector paused.

The row "DEFAULT, prepared between solves" also calls ``RobustNMPC.prepare`` after each solve,
from the state its plan predicts for the next step, as the daemon flies
(``servo.prepare_next_solve``). Its times are still those of ``solve()``, the call on the path
from frame to setpoint, warm-started from the prepared solution instead of the shifted plan;
the preparations' own times, spent while the loop waits for the next frame, are printed below
the table. It and the no-backup row load a compiled copy of their own (:func:`own_cache_dir`).

DEFAULT is :class:`SolverConfig` as it stands (no profile overrides) on the paper's problem
(no real-image rows); PROFILE is the SITL profile's control section as it flies (real-image
rows on, soft). Prints one table (a block per problem, each speed-up against its block's
reference) and, as its last line, one JSON object: for DEFAULT at N = 4 ``median_ms``,
``p99_ms``, ``max_ms``, ``ipopt_median_ms`` (the reference), ``speedup_vs_ipopt``,
``max_du_vs_ipopt``; ``p99_ms_n20`` (DEFAULT at N = 20); ``p99_ms_n20_prepared`` and
``prepare_p99_ms_n20`` (the prepared DEFAULT at N = 20: its solves, its preparations); for
PROFILE ``vis_median_ms``, ``vis_p99_ms``, ``vis_max_ms``, ``vis_speedup_vs_ipopt``,
``vis_max_du_vs_ipopt`` and ``vis_max_slack_px`` (largest visibility slack of any of its
plans, px).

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
from companion.control.config import (  # noqa: E402
    ControlConfig,
    SolverConfig,
    load_control_profile,
)
from companion.control.nmpc import RobustNMPC, with_solver  # noqa: E402

PROFILE = ROOT / "config" / "sitl.yaml"
# qpOASES as configured before enableEqualities (for the comparison row).
OLD_QPOASES = {"error_on_fail": False, "printLevel": "none", "enableEqualities": False}


@dataclass
class Stats:
    name: str
    nmpc: RobustNMPC | None
    error: str = ""
    build_s: float = 0.0
    times: list[float] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    du: list[float] = field(default_factory=list)
    slack_px: list[float] = field(default_factory=list)
    fallbacks: int = 0
    backup: int = 0  # solves whose input came from the backup QP solver or the IPOPT rescue
    prepare: bool = False  # prepare() the next solve after each one, as the daemon flies
    prep_times: list[float] = field(default_factory=list)

    def row(self, problem: str, ref_median: float) -> str:
        if self.nmpc is None:
            return f"| {problem:<13} | {self.name:<42} | unavailable: {self.error[:70]} |"
        t = np.array(self.times) * 1e3
        med = float(np.median(t))
        return (
            f"| {problem:<13} | {self.name:<42} | {'yes' if self.nmpc.compiled else 'no':>3} "
            f"| {len(t):>4} | {med:8.3f} | {np.percentile(t, 99):8.3f} | {t.max():8.3f} "
            f"| {np.median(self.iters):4.0f} | {max(self.iters):4d} | {max(self.du):9.2e} "
            f"| {self.fallbacks:3d} | {self.backup:3d} | {max(self.slack_px):8.2f} "
            f"| {ref_median / med:7.1f} |"
        )

    def summary(self) -> dict[str, float]:
        t = np.array(self.times) * 1e3
        return {
            "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()),
            "max_du": float(max(self.du)),
            "max_slack_px": float(max(self.slack_px)),
        }


HEADER = (
    "| problem       | configuration                              | jit |    n | median ms"
    " |   p99 ms |   max ms | it50 | itmx | max|du-u_ref| | fb | bkp | slack px | speedup |\n"
    "|---------------|--------------------------------------------|-----|------|----------"
    "-|----------|----------|------|------|-----------|-----|-----|----------|---------|"
)


def build(
    name: str, config: ControlConfig, design: design_mod.Design, prepare: bool = False
) -> Stats:
    t0 = time.perf_counter()
    try:
        nmpc = RobustNMPC(config, design)
    except Exception as exc:  # a plugin that cannot build this problem is a result too
        return Stats(name, None, error=f"{type(exc).__name__}: {exc}".replace("\n", " "))
    return Stats(name, nmpc, build_s=time.perf_counter() - t0, prepare=prepare)


PREPARED = "DEFAULT, prepared between solves"


def build_prepared(config: ControlConfig, design: design_mod.Design) -> Stats:
    """The DEFAULT row prepared between solves, on a compiled copy of its own."""
    own = with_solver(config, cache_dir=own_cache_dir(config, "prep"))
    return build(PREPARED, own, design, prepare=True)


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
                ref.slack_px.append(r.visibility_slack_px)
                ref.fallbacks += r.used_fallback
                # Rotate the order each step: no configuration always runs on a cold cache.
                turn[0] += 1
                k = turn[0] % max(len(live), 1)
                for s in live[k:] + live[:k]:
                    o = s.nmpc.solve(x, t)
                    s.times.append(o.solve_time_s)
                    s.iters.append(o.iterations)
                    s.du.append(float(np.max(np.abs(o.u - r.u))))
                    s.slack_px.append(o.visibility_slack_px)
                    s.fallbacks += o.used_fallback
                    s.backup += bool(o.solver) and o.solver != s.nmpc.backend.label
                    if s.prepare and o.x_pred is not None:
                        t1 = time.perf_counter()
                        s.nmpc.prepare(o.x_pred[1], t + config.delta_s)
                        s.prep_times.append(time.perf_counter() - t1)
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


def rows(problem: str, ref: Stats, others: list[Stats]) -> list[str]:
    ref_med = float(np.median(ref.times)) * 1e3
    return [s.row(problem, ref_med) for s in [ref, *others]]


def paper_problem(control: ControlConfig, n: int) -> ControlConfig:
    """The paper's problem at horizon N with the DEFAULT solver (SolverConfig's defaults)."""
    return dataclasses.replace(
        control,
        visibility=dataclasses.replace(control.visibility, enabled=False),
        dual_mode=False,
        horizon_s=round(n * control.delta_s, 10),
        solver=SolverConfig(cache_dir=control.solver.cache_dir),
    )


def own_cache_dir(config: ControlConfig, tag: str) -> str:
    """A cache directory of its own, for a row that would otherwise load DEFAULT's generated
    library and so run on code and static work memory that DEFAULT has just warmed, which no
    single controller in flight gets."""
    return str(Path(config.solver.cache_dir).expanduser() / f"bench-{tag}")


def with_visibility(control: ControlConfig, **changes: object) -> ControlConfig:
    return dataclasses.replace(
        control, visibility=dataclasses.replace(control.visibility, **changes)
    )


def visibility_margins(control: ControlConfig, design: design_mod.Design) -> dict[str, float]:
    """Worst distance (px) of a target point outside the real image, nominal closed loop from
    the paper's start, with and without the real-image constraint (profile's dual mode)."""
    cam = control.visibility.camera
    geom = vis.image_geometry(cam, 0.0, 0.0)
    out = {}
    for on in (True, False):
        c = with_visibility(control, enabled=on)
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
    table: list[str] = []

    # ---------------------------------------------------------------- N = 4, every solver
    base = paper_problem(control, 4)
    design4 = design_mod.design(base, z_star)
    ref = build(
        "opti + ipopt defaults (reference)",
        with_solver(base, method="opti_ipopt", jit=False),
        design4,
    )
    configs = [
        ("DEFAULT sqpmethod/qrqp whole C (qpoases, ipopt)", {}),
        ("sqpmethod/qrqp, jit functions only", {"generate_solver": False}),
        ("sqpmethod/qrqp, no jit", {"jit": False}),
        (
            "sqpmethod/qrqp, no backup, no rescue",
            {"backup_qpsol": "none", "rescue": "none", "cache_dir": own_cache_dir(base, "nb")},
        ),
        ("sqpmethod/qrqp, tol 1e-6", {"tol": 1e-6}),
        ("sqpmethod/qpoases", {"qpsol": "qpoases"}),
        ("sqpmethod/hpipm, no backup", {"qpsol": "hpipm", "backup_qpsol": "none"}),
        ("ipopt tuned, jit", {"method": "ipopt"}),
        ("RTI: sqpmethod/qrqp 1 iteration", {"rti": True, "backup_qpsol": "none"}),
    ]
    others = [build(name, with_solver(base, **kw), design4) for name, kw in configs]
    prepared4 = build_prepared(base, design4)
    others.insert(1, prepared4)
    run_interleaved(ref, others, base, args.seeds, args.steps)
    table += rows("N=4", ref, others)
    default4 = others[0].summary()
    ref4 = float(np.median(ref.times)) * 1e3

    # ---------------------------------------------------------------- N = 10, 20
    p99_n20 = p99_n20_prepared = prepare_p99_n20 = float("nan")
    prepared = [("N=4", prepared4)]
    for n in (10, 20):
        cfg = paper_problem(control, n)
        d = design_mod.design(cfg, z_star)
        ref_n = build("opti + ipopt defaults", with_solver(cfg, method="opti_ipopt", jit=False), d)
        prep = build_prepared(cfg, d)
        oth = [
            build("DEFAULT sqpmethod/qrqp whole C (qpoases, ipopt)", cfg, d),
            prep,
            build(
                "sqpmethod/hpipm, no backup",
                with_solver(cfg, qpsol="hpipm", backup_qpsol="none"),
                d,
            ),
            build("ipopt tuned, jit", with_solver(cfg, method="ipopt"), d),
        ]
        run_interleaved(ref_n, oth, cfg, args.seeds, args.steps)
        table += rows(f"N={n}", ref_n, oth)
        if n == 20:
            p99_n20 = oth[0].summary()["p99_ms"]
            p99_n20_prepared = prep.summary()["p99_ms"]
            prepare_p99_n20 = float(np.percentile(prep.prep_times, 99)) * 1e3
        prepared += [(f"N={n}", prep)]

    # ---------------------------------------------------------------- real-image visibility
    vis_base = dataclasses.replace(control, dual_mode=False)
    vis_ref = build(
        "opti + ipopt defaults",
        with_solver(vis_base, method="opti_ipopt", jit=False),
        design4,
    )
    profile_solver = control.solver
    vis_others = [
        build(f"PROFILE sqpmethod/{profile_solver.qpsol} soft", vis_base, design4),
        build(
            f"sqpmethod/{profile_solver.qpsol} soft, no level rows",
            with_visibility(vis_base, level_margin_px=0.0),
            design4,
        ),
        build(
            f"sqpmethod/{profile_solver.qpsol} hard rows",
            with_visibility(vis_base, soft=False, level_margin_px=0.0),
            design4,
        ),
        build(
            "qpoases soft, gaps as rows (before)",
            with_solver(vis_base, qpsol="qpoases", options={"qpsol_options": OLD_QPOASES}),
            design4,
        ),
        build("sqpmethod/qrqp (qpoases, ipopt) soft", with_solver(vis_base, qpsol="qrqp"), design4),
        build("ipopt tuned, jit, soft", with_solver(vis_base, method="ipopt"), design4),
    ]
    run_interleaved(vis_ref, vis_others, vis_base, args.seeds, args.steps)
    table += rows("N=4 + vis", vis_ref, vis_others)
    profile4 = vis_others[0].summary()
    vis_ref4 = float(np.median(vis_ref.times)) * 1e3

    print(
        f"\n## Robust NMPC solve times, {args.seeds} seeds x {args.steps} steps per block "
        "(ms, whole solve() call)\n"
    )
    print(HEADER)
    print("\n".join(table))
    print(
        "\nfb: solves that fell back (no usable solution); bkp: solves answered by the backup "
        "QP solver or the IPOPT rescue; slack px: largest visibility slack of a plan."
    )
    for problem, s in prepared:
        if s.prep_times:
            p = np.array(s.prep_times) * 1e3
            print(
                f"{problem} {PREPARED}: its {p.size} preparations (off the frame path) "
                f"took {np.median(p):.3f} / {np.percentile(p, 99):.3f} / {p.max():.3f} ms "
                "(median / p99 / max)."
            )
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
        "p99_ms_n20_prepared": round(p99_n20_prepared, 4),
        "prepare_p99_ms_n20": round(prepare_p99_n20, 4),
        "vis_median_ms": round(profile4["median_ms"], 4),
        "vis_p99_ms": round(profile4["p99_ms"], 4),
        "vis_max_ms": round(profile4["max_ms"], 4),
        "vis_speedup_vs_ipopt": round(vis_ref4 / profile4["median_ms"], 1),
        "vis_max_du_vs_ipopt": float(f"{profile4['max_du']:.3g}"),
        "vis_max_slack_px": round(profile4["max_slack_px"], 3),
    }
    print()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
