"""The solvers of problem P behind one interface (``args``/``res`` buffers, ``run()``):
CasADi's nlpsol, the whole SQP generated as C, and Opti + IPOPT; and their tuned options."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator
from typing import Any

import casadi as ca
import numpy as np

from companion.control import staged
from companion.control.config import SolverConfig
from companion.control.deadline import Deadline, deadline
from companion.control.jit import compiled_solver_library, generated_solver_library
from companion.control.nmpc_problem import NP, ProblemLayout, _Problem
from companion.control.source_edits import _edit_generated

# The NMPC's one logger, as before the backends had a module of their own: its name is what
# logging set-ups and the tests filter on.
log = logging.getLogger("companion.control.nmpc")

# Long horizons (N >= this): a cold start tries IPOPT first (control.solver.cold_start auto)
# and qrqp gets 10 iterations per QP (qp_max_iter null); see SolverConfig.
LONG_HORIZON_N = 10


def _nlpsol_options(cfg: SolverConfig, structure: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Plugin name and tuned options for ``cfg`` (``cfg.options`` override them)."""
    if cfg.method == "sqpmethod":
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if cfg.qpsol == "hpipm":
            # 1e-10 was out of reach: every QP ran to iter_max (2.3 ms median at N = 4);
            # 1e-8 and 30 iterations: 0.17 ms, same solutions (measured at N = 4; at N = 20
            # hpipm still fails on some QPs, so it stays an option, not the default).
            tol = {f"res_{r}_max": 1e-8 for r in "gbdm"}
            qp_opts |= structure | {"hpipm": {"iter_max": 30} | tol}
        if cfg.qpsol == "qrqp":
            n = structure["N"]
            # A QP that needs many active-set changes is cycling on a degenerate, indefinite
            # QP; the SQP iteration (or the backup) recovers sooner than qrqp's default of
            # 1000 would: 50 at N = 4 (a stalled solve took 3.5 ms, not 6.5 ms with 100, same
            # p99); from N = 10 on 10 (with the generated solver's dual floor, interleaved
            # with 20: N = 20 p99 3.0-3.2 against 3.7-3.9 ms, N = 10 1.38 against 1.58 ms,
            # same inputs; 100 had made the N = 20 p99 13 ms).
            # min_lam: a multiplier below 1e-10 counts as inactive, so qrqp no longer cycles
            # on degenerate active sets after a warm start (the stalls of 3.5-6.5 ms went);
            # tolerances 1e-6 (default 1e-8; the SQP's own tol stays 1e-8): p99 0.88 -> 0.56
            # ms at N = 4 with 1e-7, 1.05 -> 0.51 ms with 1e-6 in one run (QPs that chased
            # 1e-7 for 50 active-set changes mid-descent), same solutions.
            qp_opts |= {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "max_iter": cfg.qp_max_iter or (10 if n >= LONG_HORIZON_N else 200 // n),
                "min_lam": 1e-10,
                "dual_inf_tol": 1e-6,
                "constr_viol_tol": 1e-6,
            }
        elif cfg.qpsol == "osqp":
            qp_opts |= {"osqp": {"verbose": False}}
        elif cfg.qpsol == "qpoases":
            # The shooting gaps as equalities, not as rows with lb = ub: median 0.84 -> 0.52 ms,
            # p99 3.1 -> 2.0 ms with the real-image rows at N = 4, same solutions (measured).
            # CPUtime caps each QP (a cold start at N = 20 took 124 ms), a tenth of the
            # solve's limit: the deadline is checked between SQP iterations, so one QP
            # started just before it overruns it by that much at most.
            qp_opts |= {
                "printLevel": "none",
                "enableEqualities": True,
                "CPUtime": cfg.time_limit_s / 10,
            }
        # The exact Hessian is indefinite (bilinear model), yet convexifying it lost: at N = 20
        # with qrqp or hpipm, convexify_strategy regularize, eigen-clip or eigen-reflect took 7
        # SQP iterations at the median instead of 2, or went to the backup (measured).
        opts: dict[str, Any] = {
            "qpsol": cfg.qpsol,
            "qpsol_options": qp_opts,
            "hessian_approximation": "exact",
            # Full steps: with the indefinite exact Hessian of the bilinear model the line
            # search stalled ("search direction too small") near the velocity bounds, where
            # full steps converge to IPOPT's solution (measured, scripts/bench_nmpc.py).
            "max_iter_ls": 0,
            "max_iter": 1 if cfg.rti else cfg.max_iter,
            "tol_pr": cfg.tol,
            "tol_du": cfg.tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        return "sqpmethod", opts | cfg.options
    if cfg.method == "ipopt":
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "error_on_fail": False,
            "ipopt.max_iter": cfg.max_iter * 20,
            "ipopt.tol": cfg.tol,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
        }
        return "ipopt", opts | cfg.options
    raise ValueError(f"no nlpsol options for method {cfg.method!r}")


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (qpOASES prints a licence banner per instance)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _buffers(problem: _Problem) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The solver's argument (initial guess, bounds, multipliers) and result arrays, reused
    every solve."""
    lay = problem.layout
    args = {
        "x0": np.zeros(lay.nw),
        "p": np.zeros(NP),  # the measured state x_0 and the disturbance estimate
        "lbx": problem.lbw.copy(),
        "ubx": problem.ubw.copy(),
        "lbg": problem.lbg.copy(),
        "ubg": problem.ubg.copy(),
        "lam_x0": np.zeros(lay.nw),
        "lam_g0": np.zeros(lay.ng),
    }
    res = {
        "x": np.zeros(lay.nw),
        "f": np.zeros(1),
        "g": np.zeros(lay.ng),
        "lam_x": np.zeros(lay.nw),
        "lam_g": np.zeros(lay.ng),
        "lam_p": np.zeros(NP),  # the generated solver's report (_report_convergence)
    }
    return args, res


def _bound(
    fn: ca.Function, args: dict[str, np.ndarray], res: dict[str, np.ndarray]
) -> tuple[Any, Any]:
    """``fn``'s call buffer bound by name to the arrays of ``args`` and ``res``, and its
    trigger: a call then costs about 1 us and allocates nothing. The buffer allocates the
    function's memory, where a qpOASES solver prints its banner."""
    with _quiet_stdout():
        buf, trigger = fn.buffer()
    for i, key in enumerate(fn.name_in()):
        buf.set_arg(i, memoryview(args[key]))
    for i, key in enumerate(fn.name_out()):
        buf.set_res(i, memoryview(res[key]))
    return buf, trigger


# The per-stage oracle (staged.oracle_functions) against CasADi's own, relative, at build.
STAGED_TOL = 1e-9


def _staged_oracle(problem: _Problem, solver: ca.Function) -> list[ca.Function] | None:
    """``solver``'s oracle functions built from per-stage derivatives (:mod:`staged`), checked
    against its own; None when the problem has no stage calls (hpipm's rows) and, warned, when
    they do not decompose or differ (CasADi's own are then compiled)."""
    if problem.staged is None:
        return None
    try:
        functions = staged.oracle_functions(problem.staged, solver)
    except (ValueError, RuntimeError) as exc:
        log.warning("per-stage NLP functions unavailable (%s): compiling CasADi's own", exc)
        return None
    deviation = staged.max_deviation(functions, solver)
    if not deviation <= STAGED_TOL:
        log.warning(
            "per-stage NLP functions differ from CasADi's by %.1e: compiling CasADi's own",
            deviation,
        )
        return None
    return functions


class _NlpsolBackend:
    """An nlpsol Function called through ``Function.buffer`` (about 1 us of call overhead)."""

    def __init__(self, problem: _Problem, cfg: SolverConfig, name: str):
        plugin, opts = _nlpsol_options(cfg, problem.structure)
        self.label = f"{plugin}/{cfg.qpsol}" if plugin == "sqpmethod" else plugin
        # Every iteration checks the solve's deadline (set before each call).
        self.deadline: Deadline | None = deadline(cfg.cache_dir)
        opts = opts | {"iteration_callback": self.deadline.function}
        with _quiet_stdout():
            solver = ca.nlpsol(name, plugin, problem.nlp, opts)
        self.compiled = False
        if cfg.jit:
            lib = compiled_solver_library(
                solver, name, cfg.cache_dir, _staged_oracle(problem, solver)
            )
            if lib is not None:
                with _quiet_stdout():
                    solver = ca.nlpsol(name, plugin, str(lib), opts)
                self.compiled = True
        self.solver = solver
        self.args, self.res = _buffers(problem)
        self.buf, self.trigger = _bound(solver, self.args, self.res)

    def run(self) -> tuple[bool, str, int]:
        self.trigger()
        stats = self.buf.stats()
        return (
            bool(stats.get("success", False)),
            str(stats.get("return_status", "")),
            int(stats.get("iter_count", -1)),
        )


def _ipopt_first(cfg: SolverConfig, n: int) -> bool:
    """A cold start at horizon ``n`` tries the IPOPT rescue first (``cold_start``)."""
    auto = cfg.cold_start == "auto" and n >= LONG_HORIZON_N
    return cfg.ipopt_rescued and (cfg.cold_start == "ipopt" or auto)


def _stage_keys(layout: ProblemLayout) -> np.ndarray:
    """The stage-order key of each variable (:func:`kkt_order.stage_order`): stage k's x_k,
    then u_k, then its slacks (e_k, l_k). Sigma is outside the stages: the terminal row,
    which couples it with x_N, then goes last with it (the recorded N = 20 t = 3 s transient
    took 0.82 of its time in CasADi's order so, 1.06 with that row before x_N: measured)."""
    key = np.full(layout.nw, np.inf)
    for k in range(1, layout.n + 1):
        key[layout.x_index(k)] = 2.0 * k
    for k in range(layout.n):
        key[layout.u_index(k)] = 2.0 * k + 0.25
    for block in (layout.vis_slack_index, layout.level_slack_index):
        key[block] = 2.0 * np.arange(block.stop - block.start) + 0.5
    return key


class _GeneratedBackend:
    """sqpmethod + qrqp generated whole as C (the SQP loop and the QP solver compiled, no
    CasADi C++ on the call path).

    The generated solver returns no statistics: an edit of its source
    (:func:`_report_convergence`) writes its iteration count and the primal and dual
    infeasibility it tested last into its ``lam_p`` output, and success is judged there as
    CasADi's sqpmethod judges it (both <= tol); another keeps qrqp's line search from cycling
    at round-off (:func:`_floor_dual_blocking`), a third has qrqp rebuild and refactorize its
    KKT matrix from the first changed column only (:func:`_refactorize_from_change`), one
    skips arithmetic on zeros (:func:`_skip_zero_work`) and one runs its dual line search on
    crossing times (:func:`_dual_blocking_by_crossings`); from N = 10 qrqp factorizes in
    stage order (:mod:`companion.control.kkt_order`). Its NLP functions are built per stage
    (:mod:`staged`) when the problem allows. Raises RuntimeError when this machine cannot
    compile it (the caller then uses :class:`_NlpsolBackend`). The edits are those of
    :mod:`companion.control.source_edits`.
    """

    def __init__(self, problem: _Problem, cfg: SolverConfig, name: str):
        plugin, opts = _nlpsol_options(cfg, problem.structure)
        opts = opts | {"calc_lam_p": False}
        with _quiet_stdout():
            solver = ca.nlpsol(name, plugin, problem.nlp, opts)
        # With the per-stage oracle, the generated SQP calls it from the same library: it is
        # compiled first on its own (an nlpsol generates from a loaded oracle), then with it.
        oracle = _staged_oracle(problem, solver)
        if oracle is not None:
            loaded = compiled_solver_library(solver, f"{name}_oracle", cfg.cache_dir, oracle)
            if loaded is None:
                oracle = None
            else:
                # CasADi 3.8 generates a call of nlp_grad it does not need (nor declare) from
                # a loaded oracle unless told not to build it.
                with _quiet_stdout():
                    solver = ca.nlpsol(name, plugin, str(loaded), opts | {"no_nlp_grad": True})
        # Stage order only where no cold start runs qrqp: from the local law's rollout its
        # KKT matrices are singular, and qrqp's singular step, which depends on the column
        # order, then failed (N = 4, stage order: 4 of 4 cold starts went to the backup, 11
        # SQP iterations instead of 6; its other solves no faster, medians 0.116-0.136 ms
        # against 0.125-0.136). From N = 10: 9-35 % off the N = 20 median and p99 (measured).
        keys = _stage_keys(problem.layout) if _ipopt_first(cfg, problem.layout.n) else None
        lib = generated_solver_library(
            [solver], f"{name}_gen", cfg.cache_dir, lambda s: _edit_generated(s, keys), oracle
        )
        if lib is None:
            raise RuntimeError("the generated solver could not be compiled")
        self.solver = ca.external(name, str(lib))
        self.deadline: Deadline | None = None  # generated C: bounded by its iterations
        self.tol = cfg.tol
        self.label = f"{plugin}/{cfg.qpsol}"
        self.compiled = True
        self.args, self.res = _buffers(problem)
        self.buf, self.trigger = _bound(self.solver, self.args, self.res)

    def run(self) -> tuple[bool, str, int]:
        try:
            self.trigger()
        except RuntimeError as exc:  # a nonzero return (a failed QP): the next attempt runs
            return False, f"generated solver failed: {exc}", -1
        iters, pr_inf, du_inf = self.res["lam_p"][:3].tolist()
        # NaN fails both comparisons.
        if pr_inf < self.tol and du_inf < self.tol:
            return True, "Solve_Succeeded", int(iters)
        return False, f"not converged (primal {pr_inf:.1e}, dual {du_inf:.1e})", int(iters)


class _OptiBackend:
    """CasADi Opti + IPOPT at its default options: the paper's set-up (a reference, slower)."""

    def __init__(self, problem: _Problem, cfg: SolverConfig):
        lay = problem.layout
        self.opti = ca.Opti()
        self.w = self.opti.variable(lay.nw)
        # Opti parameters must be finite: only the finite bounds are parameters.
        self.box = np.flatnonzero(np.isfinite(problem.lbw) & np.isfinite(problem.ubw))
        lower_only = np.flatnonzero(np.isfinite(problem.lbw) & ~np.isfinite(problem.ubw))
        self.lbx = self.opti.parameter(self.box.size)
        self.ubx = self.opti.parameter(self.box.size)
        self.x0 = self.opti.parameter(NP)
        wp = [problem.nlp["x"], problem.nlp["p"]]
        f = ca.Function("f", wp, [problem.nlp["f"]])
        gfun = ca.Function("g", wp, [problem.nlp["g"]])
        self.opti.minimize(f(self.w, self.x0))
        self.opti.subject_to(self.opti.bounded(self.lbx, self.w[self.box.tolist()], self.ubx))
        if lower_only.size:
            self.opti.subject_to(self.w[lower_only.tolist()] >= problem.lbw[lower_only])
        gw = gfun(self.w, self.x0)
        eq = np.flatnonzero(problem.lbg == problem.ubg)
        ineq = np.flatnonzero(problem.lbg != problem.ubg)
        if eq.size:
            self.opti.subject_to(gw[eq.tolist()] == problem.lbg[eq])
        if ineq.size:
            self.opti.subject_to(gw[ineq.tolist()] <= problem.ubg[ineq])
        # Output options only: the algorithm runs at IPOPT's defaults.
        self.opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self.args, self.res = _buffers(problem)
        self._gfun = gfun
        self.compiled = False
        self.label = "opti/ipopt"
        # The reference at IPOPT's defaults, for benchmarks: no limit of its own.
        self.deadline: Deadline | None = None

    def run(self) -> tuple[bool, str, int]:
        self.opti.set_value(self.lbx, self.args["lbx"][self.box])
        self.opti.set_value(self.ubx, self.args["ubx"][self.box])
        self.opti.set_value(self.x0, self.args["p"])
        self.opti.set_initial(self.w, self.args["x0"])
        try:
            sol = self.opti.solve()
            wv = np.asarray(sol.value(self.w)).ravel()
            stats = sol.stats()
        except RuntimeError:
            wv = np.asarray(self.opti.debug.value(self.w)).ravel()
            stats = self.opti.stats()
        self.res["x"][:] = wv
        self.res["g"][:] = np.asarray(self._gfun(wv, self.args["p"])).ravel()
        # Opti's multiplier vector is ordered by its own constraints: not used for warm starts.
        self.res["lam_x"][:] = 0.0
        self.res["lam_g"][:] = 0.0
        return (
            bool(stats.get("success", False)),
            str(stats.get("return_status", "")),
            int(stats.get("iter_count", -1)),
        )


_Backend = _NlpsolBackend | _GeneratedBackend | _OptiBackend
