"""Robust NMPC of the IBVS model: problem P (eq. (9)) and Algorithm 1, with a safe fallback.

Decision vector (multiple shooting, stage-wise so structure-exploiting QP solvers see it):
``w = (u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}[, sigma][, e_0..e_N][, l_0..l_N], x_N)`` with x (7,
s and v^v in V), u (4, h in V [m/s^2] and psidot [rad/s]), sigma the terminal penalty's slack,
e_k (px) the soft real-image rows' slacks and l_k (px) the level-room rows'; for hpipm, which
admits no input at stage N, the terminal slack is carried as ``(u_{N-1}, nu), (x_N, sigma)``
with ``nu - sigma = 0`` (and the real-image rows must be hard). The measured state x_0 is the
NLP's parameter ``p``, not a variable fixed by equal bounds: every QP is then 7 rows smaller
(its KKT system 81 -> 74 rows at N = 4: the QPs 20 % faster, same solutions; measured).
Constraints, in order: per stage ``F(x_k, u_k) - x_{k+1} = 0`` (RK4 over delta, ``substeps``)
then the real-image rows of (x_k, u_k) when enabled (``V(x_k, u_k) - e_k <= 0``, px) and the
level-room rows of x_k (``VL(x_k) - l_k <= 0``, px); then those of the end of the horizon
(x_N, u_{N-1}) and the terminal row. A measured state outside X is solved from, not refused;
the tightened boxes of the design file bound x_1..x_N (hard, as U).

Cost: ``delta * sum_k (|x_k - xr|_Q^2 + |u_k|_R^2) + |x_N - xr|_P^2`` (+ ``rho * sigma`` with
the terminal penalty, + ``slack_weight * sum_k e_k`` with soft real-image rows and
``level_slack_weight * sum_k l_k`` with the level-room rows: exact L1 penalties). Terminal
modes: ``penalty`` (``|x_N - xr|_P^2 - eps^2 <= sigma``, sigma >= 0), ``hard``, ``off``.

A solve tries, in order: the primary solver from the shifted previous solution, the primary
from the rollout of the local law (a stale guess can stall the SQP), the backup QP solver,
then the IPOPT rescue; a cold start (no warm start) from N = 10 on tries the IPOPT rescue
first (``control.solver.cold_start``). :meth:`RobustNMPC.solve` never raises: when nothing
converges it returns the last plan's next input (Theorem 1's candidate) or ``K (x - xr)``
saturated to U, ``used_fallback=True``.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from companion.control import staged
from companion.control import visibility as vis
from companion.control.config import ControlConfig, SolverConfig
from companion.control.deadline import Deadline, deadline
from companion.control.design import Design, design_inputs, fingerprint
from companion.control.envelope import braking_bounds, outside
from companion.control.jit import compiled_solver_library, generated_solver_library
from companion.control.kkt_order import stage_ordered_qr
from companion.control.model import NU, NX, X_REF, f_casadi, rk4

log = logging.getLogger(__name__)

BOUND_TOL = 1e-6  # IPOPT relaxes bounds by ~1e-8; anything beyond this is a real violation
GAP_TOL = 1e-5
MAX_STATE = 1e3  # beyond this a measured state is garbage, not a state to solve from
# Long horizons (N >= this): a cold start tries IPOPT first (control.solver.cold_start auto)
# and qrqp gets 10 iterations per QP (qp_max_iter null); see SolverConfig.
LONG_HORIZON_N = 10
# IPOPT's multipliers below this are an interior point's, not an active set's (its tol: 1e-8).
INTERIOR_LAM = 1e-6


class SolveStatus(enum.StrEnum):
    SOLVED = "solved"
    NOT_CONVERGED = "not_converged"  # iteration limit, but the iterate is feasible: used
    DUAL_MODE = "dual_mode"  # inside Omega(eps): u = K (x - xr), no solve
    INFEASIBLE = "infeasible"
    FAILED = "failed"
    INVALID_INPUT = "invalid_input"


@dataclass(frozen=True)
class SolveResult:
    """One control step. ``u`` (4,) = (h [m/s^2, V], psidot [rad/s]) to apply now;
    ``x_pred`` (N+1, 7) and ``u_pred`` (N, 4) the predicted nominal trajectory (None on a
    fallback without a usable prediction); ``solve_time_s`` wall time of the whole call,
    ``solve_cpu_s`` the CPU time its thread spent in it (what the budget bounds once the host
    is busy: a thread the OS holds off for 100 ms has a long wall time it did not solve in)."""

    u: np.ndarray
    x_pred: np.ndarray | None
    u_pred: np.ndarray | None
    status: SolveStatus
    iterations: int
    solve_time_s: float
    in_terminal_set: bool
    hard_terminal_ok: bool
    used_fallback: bool
    fallback: str = ""  # "shifted_plan" (the last plan's next input) or "feedback" (K x^)
    solver: str = ""  # which solver produced u, e.g. "sqpmethod/qrqp" or its backup
    cost: float = math.nan
    message: str = ""
    t_s: float | None = None
    # Largest soft-visibility slack of the plan (px at the image edge; 0 = every predicted
    # point inside its window, > 0 = the camera constraint could not be met by that much).
    visibility_slack_px: float = 0.0
    solve_cpu_s: float = math.nan


@dataclass(frozen=True)
class ProblemLayout:
    n: int
    nw: int
    ng: int
    nvis: int
    has_slack: bool
    carry: bool = False  # slack also carried as sigma after x_N (hpipm layout)
    n_vis_slack: int = 0  # soft visibility: e_0..e_N between sigma and x_N
    nlevel: int = 0  # level-room rows per stage
    n_level_slack: int = 0  # their slacks l_0..l_N, right after e_0..e_N

    def x_index(self, k: int) -> slice:
        """x_k in w, k = 1..N (x_0 is the parameter)."""
        if not 1 <= k <= self.n:
            raise IndexError(f"x_{k} is not a decision variable (1 <= k <= {self.n})")
        tail = int(self.has_slack) + self.n_vis_slack + self.n_level_slack
        base = k * (NX + NU) - NX + (tail if k == self.n else 0)
        return slice(base, base + NX)

    @property
    def vis_slack_index(self) -> slice:
        """The visibility slacks e_0..e_N (e_k relaxes the rows of stage k, e_N those of the
        end of the horizon); an empty slice with hard rows."""
        base = self.slack_index + int(self.has_slack)
        return slice(base, base + self.n_vis_slack)

    @property
    def level_slack_index(self) -> slice:
        """The level-room slacks l_0..l_N (empty without level rows)."""
        base = self.vis_slack_index.stop
        return slice(base, base + self.n_level_slack)

    @property
    def soft_slack_index(self) -> slice:
        """Both slack blocks, e_0..e_N then l_0..l_N."""
        return slice(self.vis_slack_index.start, self.level_slack_index.stop)

    @property
    def slack_index(self) -> int:
        """Index of sigma (right after u_{N-1}, before x_N); only with the terminal penalty."""
        return self.n * (NX + NU) - NX

    def u_index(self, k: int) -> slice:
        base = k * (NX + NU)
        return slice(base, base + NU)

    @property
    def x_flat(self) -> np.ndarray:
        """Indices in w of x_1..x_N, stacked."""
        return np.concatenate([np.arange(NX) + self.x_index(k).start for k in range(1, self.n + 1)])

    @property
    def u_flat(self) -> np.ndarray:
        """Indices in w of u_0..u_{N-1}, stacked."""
        return np.concatenate([np.arange(NU) + self.u_index(k).start for k in range(self.n)])

    @property
    def stage_g(self) -> int:
        return NX + self.nvis + self.nlevel


class _Problem:
    """The NLP of problem P as CasADi expressions plus its numeric bounds."""

    def __init__(
        self,
        config: ControlConfig,
        design: Design,
        z_star: float,
        desired_yaw: float,
        stage_local: bool = False,
        x_ref: np.ndarray = X_REF,
    ):
        n = config.n_steps
        self.config = config
        self.z_star = z_star
        u_max = config.bounds.u_max
        Q = np.diag(config.weights.q_diag)
        R = np.diag(config.weights.r_diag)
        P = design.P
        xs = ca.SX.sym("xs", NX)
        us = ca.SX.sym("us", NU)
        F = ca.Function(
            "F",
            [xs, us],
            [rk4(lambda a, b: f_casadi(a, b, z_star), xs, us, config.delta_s, config.substeps)],
        )
        vis_cfg = config.visibility
        self.geometry: vis.ImageGeometry | None = None
        V = None
        if vis_cfg.enabled:
            if vis_cfg.camera is None:
                raise ValueError("control.visibility.enabled needs the camera facts")
            # Whole discs: a disc cut by the image edge is a blob the detector rejects, and
            # the loop then flies on old features (one in 98 campaign flights lost the view so).
            self.geometry = vis.image_geometry(
                vis_cfg.camera, desired_yaw, vis_cfg.margin_px, discs=True
            )
            V = ca.Function(
                "V",
                [xs, us],
                # In pixels at the image edge (the LSE terms are in focal lengths): slacks and
                # multipliers then come out in px and cost per px, of the cost's own scale.
                [
                    self.geometry.f_px
                    * ca.vertcat(*vis.aggregated_terms(xs, us, self.geometry, z_star, ca, 200.0))
                ],
            )
        nvis = V.size1_out(0) if V is not None else 0
        soft = V is not None and vis_cfg.soft
        # Level-room rows (soft, own slack): the target inside the image seen at level
        # attitude with a wider margin, so the plan keeps room to tilt. Without them the
        # NMPC descended from low starts near the edge into states where any braking tilt
        # pushes the target out, which T = 0.4 s does not see coming.
        VL = None
        if soft and vis_cfg.level_margin_px > 0:
            g_level = vis.image_geometry(vis_cfg.camera, desired_yaw, vis_cfg.level_margin_px)
            level = ca.DM.zeros(NU)  # h = 0: hover thrust, level attitude
            VL = ca.Function(
                "VL",
                [xs],
                [
                    g_level.f_px
                    * ca.vertcat(*vis.aggregated_terms(xs, level, g_level, z_star, ca, 200.0))
                ],
            )
        nlevel = VL.size1_out(0) if VL is not None else 0
        if soft and stage_local:
            raise ValueError(
                "soft visibility rows need slacks that span stages, which hpipm's stage "
                "structure cannot carry: use qrqp or qpoases (or visibility.soft: false)"
            )
        mode = config.terminal.mode
        has_slack = mode == "penalty"

        w: list[Any] = []
        lbw: list[np.ndarray] = []
        ubw: list[np.ndarray] = []
        g: list[Any] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []

        def leq_zero(expr: Any, rows: int) -> None:
            g.append(expr)
            lbg.append(np.full(rows, -np.inf))
            ubg.append(np.zeros(rows))

        X = [ca.SX.sym(f"x{k}", NX) for k in range(n + 1)]  # X[0]: the parameter
        U = [ca.SX.sym(f"u{k}", NU) for k in range(n)]
        # Soft rows: V(x_k, u_k) - e_k <= 0, e_k >= 0 (one slack per predicted step, shared by
        # its edges: only one edge of a small target can be violated at a time).
        E = [ca.SX.sym(f"e{k}") for k in range(n + 1)] if soft else [0.0] * (n + 1)
        L = [ca.SX.sym(f"l{k}") for k in range(n + 1)] if VL is not None else []
        eps2 = design.eps**2
        # hpipm (stage_local) admits no input at stage N, so the penalty's slack is carried as
        # an 8th "state" sigma of stage N, fed by a 5th input nu of stage N-1 (nu - sigma = 0).
        carry = stage_local and mode == "penalty"
        if carry:
            nu_s = ca.SX.sym("nu_sigma")
            sigma = ca.SX.sym("sigma")
        # Each stage function's output stands in g as a symbol of its own (staged.StagedNLP),
        # so that the compiled derivatives are built per stage; hpipm's rows nest one call in
        # another and stay as they are.
        calls: list[staged.StageCall] = []

        def stage(fn: ca.Function, *args: Any) -> Any:
            if stage_local:
                return fn(*args)
            out = ca.SX.sym(f"{fn.name()}{len(calls)}", fn.size1_out(0))
            calls.append(staged.StageCall(fn, args, out))
            return out

        J: Any = 0
        for k in range(n):
            if k > 0:
                w.append(X[k])
                lbw.append(-design.bounds[k])
                ubw.append(design.bounds[k])
            w.append(U[k])
            lbw.append(-u_max)
            ubw.append(u_max)
            e = X[k] - x_ref
            J += config.delta_s * (ca.bilin(Q, e, e) + ca.bilin(R, U[k], U[k]))
            x_next = stage(F, X[k], U[k])
            if carry and k == n - 1:
                w.append(nu_s)
                lbw.append(np.zeros(1))
                ubw.append(np.full(1, np.inf))
                g.append(ca.vertcat(x_next - X[k + 1], nu_s - sigma))
                lbg.append(np.zeros(NX + 1))
                ubg.append(np.zeros(NX + 1))
            else:
                g.append(x_next - X[k + 1])
                lbg.append(np.zeros(NX))
                ubg.append(np.zeros(NX))
            if V is not None:
                leq_zero(stage(V, X[k], U[k]) - E[k], nvis)
            if VL is not None:
                # Also at k = 0 (a constant row there): every stage has the same rows.
                leq_zero(stage(VL, X[k]) - L[k], nlevel)
            if stage_local and V is not None and k == n - 1:
                # hpipm: every row involves one stage, so the end of the horizon is written
                # on F(x_{N-1}, u_{N-1}) (= x_N when feasible).
                leq_zero(V(x_next, U[k]), nvis)
        if V is not None and not stage_local:
            leq_zero(stage(V, X[n], U[n - 1]) - E[n], nvis)
            if VL is not None:
                leq_zero(stage(VL, X[n]) - L[n], nlevel)
        e_n = X[n] - x_ref
        if mode == "penalty" and not carry:
            sigma = ca.SX.sym("sigma")
            w.append(sigma)
            lbw.append(np.zeros(1))
            ubw.append(np.full(1, np.inf))
        if soft:
            w += E
            lbw.append(np.zeros(n + 1))
            ubw.append(np.full(n + 1, np.inf))
            J += vis_cfg.slack_weight * ca.sum1(ca.vertcat(*E))
        if L:
            w += L
            lbw.append(np.zeros(n + 1))
            ubw.append(np.full(n + 1, np.inf))
            J += vis_cfg.level_slack_weight * ca.sum1(ca.vertcat(*L))
        w.append(X[n])
        lbw.append(-design.bounds[n])
        ubw.append(design.bounds[n])
        if carry:
            w.append(sigma)
            lbw.append(np.zeros(1))
            ubw.append(np.full(1, np.inf))
        if mode == "penalty":
            J += config.terminal.penalty_weight * sigma
            leq_zero(ca.bilin(P, e_n, e_n) - eps2 - sigma, 1)
        elif mode == "hard":
            leq_zero(ca.bilin(P, e_n, e_n) - eps2, 1)
        J += ca.bilin(P, e_n, e_n)
        w_all, g_all = ca.vertcat(*w), ca.vertcat(*g)
        outs = [c.out for c in calls]
        g_inline = ca.substitute([g_all], outs, [c.function(*c.args) for c in calls])[0]
        self.nlp = {"x": w_all, "p": X[0], "f": J, "g": g_inline}
        self.staged = staged.StagedNLP(w_all, X[0], J, g_all, tuple(calls)) if calls else None
        self.lbw = np.concatenate(lbw)
        self.ubw = np.concatenate(ubw)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.layout = ProblemLayout(
            n=n,
            nw=self.lbw.size,
            ng=self.lbg.size,
            nvis=nvis,
            has_slack=has_slack,
            carry=carry,
            n_vis_slack=(n + 1) if soft else 0,
            nlevel=nlevel,
            n_level_slack=len(L),
        )
        n_term = 0 if mode == "off" else 1
        # Stage structure for hpipm (stage_local): [u0 x1 u1 .. x_{N-1} u_{N-1} (nu) x_N
        # (sigma)]; stage 0 has no state (x_0 is the parameter).
        self.structure = {
            "N": n,
            "nx": [0] + [NX] * (n - 1) + [NX + int(carry)],
            "nu": [NU] * (n - 1) + [NU + int(carry)] + [0],
            "ng": [nvis] * (n - 1) + [2 * nvis] + [n_term],
        }
        self.F = F
        self.V = V
        # The saturated local law rolled out over the horizon (dual mode, cold starts), with
        # the smallest visibility slacks that make it feasible (zeros with hard rows).
        x_in = ca.SX.sym("x0", NX)
        xk = x_in
        cols_x, cols_u, cols_e = [xk], [], []
        for _ in range(n):
            uk = local_law(design.K, xk, x_ref, u_max)
            if soft:
                cols_e.append(ca.fmax(0, ca.mmax(V(xk, uk))))
            xk = F(xk, uk)
            cols_x.append(xk)
            cols_u.append(uk)
        if soft:
            cols_e.append(ca.fmax(0, ca.mmax(V(xk, cols_u[-1]))))
        if VL is not None:
            cols_e += [ca.fmax(0, ca.mmax(VL(col))) for col in cols_x]
        e_out = ca.vertcat(*cols_e) if soft else ca.SX(0, 1)
        self.rollout = ca.Function(
            "rollout", [x_in], [ca.horzcat(*cols_x), ca.horzcat(*cols_u), e_out]
        )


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


# The shift's inputs (a solution's entries) and the guess entries it writes from them.
SHIFTED = {"x": "x0", "lam_x": "lam_x0", "lam_g": "lam_g0"}


def local_law(K: np.ndarray, x: Any, x_ref: np.ndarray, u_max: np.ndarray) -> Any:
    """``K (x - xr)`` saturated to U on CasADi symbols (the rollout and the shift's new stage)."""
    return ca.fmin(ca.fmax(ca.mtimes(K, x - x_ref), -u_max), u_max)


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
        "p": np.zeros(NX),  # the measured state x_0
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
        "lam_p": np.zeros(NX),  # the generated solver's report (_report_convergence)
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


# The generated sqpmethod returns no statistics, and with calc_lam_p off it copies its lam_p
# output onto itself; that slot then carries the loop's own convergence figures.
_LAM_P_COPY = f"if (d_nlp.lam_p) casadi_copy(d_nlp.lam_p, {NX}, d_nlp.lam_p);"
_SQP_REPORT = """if (d_nlp.lam_p) {
    casadi_int i_nan;
    casadi_real nonfinite = 0;
    for (i_nan = 0; i_nan < p_nlp.nx + p_nlp.ng; ++i_nan) {
      nonfinite += (d_nlp.z[i_nan] - d_nlp.z[i_nan]) + (d_nlp.lam[i_nan] - d_nlp.lam[i_nan]);
    }
    d_nlp.lam_p[0] = iter_count;
    d_nlp.lam_p[1] = pr_inf + nonfinite;
    d_nlp.lam_p[2] = du_inf + nonfinite;
  }"""


def _report_convergence(source: str) -> str:
    """``source`` with the SQP's figures written into its ``lam_p`` output: (iterations,
    primal infeasibility, dual infeasibility), the two infinity norms the loop tested last,
    at the point it returns. Both are NaN unless every value of x, g and the multipliers is
    finite: CasADi's norms use fmax, which skips NaN, so a NaN iterate passed the loop's test
    (and a KKT check built from the same norms) as converged. Raises RuntimeError when the
    line is not there exactly once (another CasADi's generator)."""
    if source.count(_LAM_P_COPY) != 1:
        raise RuntimeError("the generated SQP's lam_p line was not found")
    return source.replace(_LAM_P_COPY, _SQP_REPORT)


# qrqp's acceptable dual error in its line search, as CasADi 3.8 generates it.
_QRQP_EDU = "d->edu = casadi_fmax(d->du, (0.5 * p->dual_inf_tol / p->constr_viol_tol) * d->pr);"
_QRQP_EDU_FLOOR = "d->edu = casadi_fmax(d->edu, 0.5 * p->dual_inf_tol);"


def _floor_dual_blocking(source: str) -> str:
    """``source`` with qrqp's acceptable dual error in the line search kept at least half its
    dual tolerance; unchanged (and logged) when the anchor is not there exactly once.

    qrqp lets a step raise |du| only up to the current |du|. Once |du| is at round-off (1e-9,
    far below the 1e-6 tolerance), any step blocks on round-off: qrqp then enforces a bound
    "to reduce |du|", the KKT system turns singular, it drops the bound "for regularity", and
    so on to its iteration limit (traced at N = 20: 20 such iterations, 2 ms for a solve with
    no active-set change). With the floor the same solve takes 0.5 ms and returns the same
    solution; at N = 20, solves over 2 ms went from 23 to 12 of 600 (both builds interleaved
    on the same states; inputs equal to 1e-11), at N = 4 and 10 nothing changed (measured)."""
    if source.count(_QRQP_EDU) != 1:
        log.warning("qrqp's line search not found in the generated code: left as generated")
        return source
    return source.replace(_QRQP_EDU, f"{_QRQP_EDU}\n  {_QRQP_EDU_FLOOR}")


# qrqp's KKT columns as CasADi 3.8 generates their copy into the factorized matrix, its
# factorization, the start of its QP (reset) and the QR's column loop.
_QRQP_KKT_COPY = """    for (k=kkt_colind[i]; k<kkt_colind[i+1]; ++k) {
      d->nz_kkt[k] = d->w[kkt_row[k]];
      d->w[kkt_row[k]] = 0;
    }"""
_QRQP_KKT_MARKED = """    for (k=kkt_colind[i]; k<kkt_colind[i+1]; ++k) {
      if (d->nz_kkt[k] != d->w[kkt_row[k]]) d->iw[i] = 1;
      d->nz_kkt[k] = d->w[kkt_row[k]];
      d->w[kkt_row[k]] = 0;
    }"""
_QRQP_FACTORIZE = """  casadi_qrqp_kkt(d);
  casadi_qr(p->sp_kkt, d->nz_kkt, d->w, p->sp_v, d->nz_v, p->sp_r,
            d->nz_r, d->beta, p->prinv, p->pc);"""
_QRQP_REFACTORIZE = """  casadi_qrqp_kkt(d);
  d->kkt_compare = 0;
  {
    casadi_int c0;
    for (c0=0; c0<p->qp->nz && !d->iw[p->pc[c0]]; ++c0) {}
    casadi_qr_from(p->sp_kkt, d->nz_kkt, d->w, p->sp_v, d->nz_v, p->sp_r,
                   d->nz_r, d->beta, p->prinv, p->pc, c0);
  }"""
_QRQP_RESET_END = """  d->index = -2;
  d->sign = 0;
  d->r_index = -2;"""
_QRQP_RESET_POISON = """  for (i=0; i<p->sp_kkt[2+p->qp->nz]; ++i) d->nz_kkt[i] = NAN;
  d->kkt_compare = 0;
"""
# qrqp's KKT rebuild (its loop head), its active-set change, the transposed factorization of
# its singular step and the end of its memory struct, as CasADi 3.8 generates them.
_QRQP_KKT_HEAD = """  casadi_clear(d->w, p->qp->nz);
  for (i=0; i<p->qp->nz; ++i) {
    if (i<p->qp->nx) {"""
_QRQP_KKT_CHANGED_ONLY = """  casadi_clear(d->w, p->qp->nz);
  for (i=0; i<p->qp->nz; ++i) {
    d->iw[i] = 0;
    if (!d->kkt_compare
        && (kkt_colind[i] == kkt_colind[i+1] || !isnan(d->nz_kkt[kkt_colind[i]]))) continue;
    if (i<p->qp->nx) {"""
_QRQP_FLIP = "    d->lam[d->index] = d->sign==0 ? 0 : d->sign > 0 ? p->dmin : -p->dmin;\n"
_QRQP_FLIP_POISON = """    {
      casadi_int k;
      const casadi_int* kkt_colind = p->sp_kkt + 2;
      for (k=kkt_colind[d->index]; k<kkt_colind[d->index+1]; ++k) d->nz_kkt[k] = NAN;
    }
"""
_QRQP_SINGULAR_QR = """    casadi_qr(p->sp_kkt, d->nz_kkt, d->w, p->sp_v, d->nz_v, p->sp_r, d->nz_r,
              d->beta, p->prinv, p->pc);
"""
_QRQP_DATA_END = "  casadi_int iter;\n};"
_QR_HEAD = "void casadi_qr(const casadi_int* sp_a,"
_QR_PARAMS = "const casadi_int* prinv, const casadi_int* pc) {"
_QR_LOOP = "   for (c=0; c<ncol; ++c) {"


def _refactorize_from_change(source: str) -> str:
    """``source`` with qrqp rebuilding and refactorizing its KKT matrix only from the first
    column (in the QR's order) that changed since the matrix its factors hold; unchanged (and
    logged) when an anchor is not there exactly once.

    qrqp rebuilds and refactorizes the whole KKT matrix at every iteration, though an
    active-set change changes one column, and a step without one none. A Householder QR's
    first columns depend on the matrix's first columns alone, so those factors stand; the
    numbers are the same (the columns from the first change on are computed as before).

    The matrix the factors hold is qrqp's own copy (``nz_kkt``). Its columns are set to NaN
    where they go stale: all of them when a QP starts (the SQP's function evaluations share
    that memory between QPs, and H and A are new), so the first factorization of every QP is
    whole, and a column when the active-set change flips its constraint (the only change
    within a QP: H, A and the other columns' status stay). Only NaN columns are rebuilt. The
    singular step factorizes the transposed matrix in that memory; the rebuild after it
    compares every column with it instead, as its first columns may still stand."""
    start = source.find(_QR_HEAD)
    end = source.find("\n }\n", start) + len("\n }\n")
    qr = source[start:end] if start >= 0 else ""
    anchors = {
        _QRQP_KKT_HEAD: source,
        _QRQP_KKT_COPY: source,
        _QRQP_FACTORIZE: source,
        _QRQP_RESET_END: source,
        _QRQP_FLIP: source,
        _QRQP_SINGULAR_QR: source,
        _QRQP_DATA_END: source,
        _QR_HEAD: source,
        _QR_PARAMS: qr,
        _QR_LOOP: qr,
    }
    if any(text.count(anchor) != 1 for anchor, text in anchors.items()):
        log.warning("qrqp's factorization not found in the generated code: left as generated")
        return source
    # The QR from column c0 on: the generated casadi_qr, renamed, skipping R's first columns.
    qr_from = (
        qr.replace(_QR_HEAD, "static void casadi_qr_from(const casadi_int* sp_a,")
        .replace(_QR_PARAMS, _QR_PARAMS.replace(") {", ", casadi_int c0) {"))
        .replace(_QR_LOOP, "   nz_r += r_colind[c0];\n   for (c=c0; c<ncol; ++c) {")
    )
    return (
        source.replace(qr, qr + qr_from)
        .replace(_QRQP_KKT_HEAD, _QRQP_KKT_CHANGED_ONLY)
        .replace(_QRQP_KKT_COPY, _QRQP_KKT_MARKED)
        .replace(_QRQP_FACTORIZE, _QRQP_REFACTORIZE)
        .replace(_QRQP_RESET_END, _QRQP_RESET_POISON + _QRQP_RESET_END)
        .replace(_QRQP_FLIP, _QRQP_FLIP + _QRQP_FLIP_POISON)
        .replace(_QRQP_SINGULAR_QR, _QRQP_SINGULAR_QR + "    d->kkt_compare = 1;\n")
        .replace(_QRQP_DATA_END, _QRQP_DATA_END.replace("};", "  int kkt_compare;\n};"))
    )


# A Householder reflection's application in the QR and in its products, as CasADi 3.8
# generates them; and qrqp's sensitivity of the constraints to one variable.
_QR_REFLECT = """       alpha *= beta[r];
       for (k1=v_colind[r]; k1<v_colind[r+1]; ++k1) x[v_row[k1]] -= alpha*nz_v[k1];
"""
_QR_MV_REFLECT = """    alpha *= beta[c];
    for (k=colind[c]; k<colind[c+1]; ++k) x[row[k]] -= alpha*v[k];
"""
_QRQP_SENS = """    d->sens[i] = d->infeas[i] > 0 ? -1. : 1.;
    casadi_mv(d->qp->a, p->qp->sp_a, d->sens, d->sens + p->qp->nx, 0);"""
_QRQP_SENS_COLUMN = """    d->sens[i] = d->infeas[i] > 0 ? -1. : 1.;
    {
      casadi_int k;
      const casadi_int *a_colind = p->qp->sp_a + 2, *a_row = a_colind + p->qp->nx + 1;
      for (k=a_colind[i]; k<a_colind[i+1]; ++k) {
        d->sens[p->qp->nx + a_row[k]] += d->qp->a[k] * d->sens[i];
      }
    }"""


def _skip_zero_work(source: str) -> str:
    """``source`` without two kinds of arithmetic on zeros; unchanged (and logged) when an
    anchor is not there exactly once. The values are the same, up to the sign of a zero.

    - A Householder reflection whose coefficient is exactly zero (the vector's entries on
      its support are zero: unit columns of active bounds, sparse right-hand sides) is not
      applied; a zero coefficient implies finite entries, so applying it changes nothing.
    - qrqp's sensitivity of the constraints to one variable multiplies A by a unit vector:
      it takes that column of A instead of the whole product.

    With the rebuild of changed columns only (:func:`_refactorize_from_change`), 7-10 % off
    the N = 20 transients (replayed) and 5 % off the N = 4 and N = 20 medians (closed loop,
    interleaved), with the same inputs bit for bit (measured)."""
    anchors = (_QR_REFLECT, _QR_MV_REFLECT, _QRQP_SENS)
    if any(source.count(anchor) != 1 for anchor in anchors):
        log.warning("qrqp's QR or sensitivity not found in the generated code: left as generated")
        return source
    return (
        source.replace(_QR_REFLECT, f"       if (alpha != 0) {{\n{_QR_REFLECT}       }}\n")
        .replace(_QR_MV_REFLECT, f"    if (alpha == 0) continue;\n{_QR_MV_REFLECT}")
        .replace(_QRQP_SENS, _QRQP_SENS_COLUMN)
    )


# qrqp's dual line search as CasADi 3.8 generates it.
_QRQP_DUAL_BLOCKING = """casadi_int casadi_qrqp_dual_blocking(struct casadi_qrqp_data* d) {
  casadi_int i, n_tau, j, k, du_index;
  casadi_real tau_k, dtau, new_infeas, tau1, infeas, tinfeas;
  const casadi_int *at_colind, *at_row;
  const struct casadi_qrqp_prob* p = d->prob;
  at_row = (at_colind = p->sp_at+2) + p->qp->na + 1;
  n_tau = casadi_qrqp_dual_breakpoints(d, d->w, d->iw, d->tau);
  du_index = -1;
  tau_k = 0.;
  for (j=0; j<n_tau; ++j) {
    dtau = d->w[j] - tau_k;
    for (k=0; k<p->qp->nx; ++k) {
      infeas  = d->infeas[k];
      tinfeas  = d->tinfeas[k];
      if (casadi_fabs(tinfeas)<1e-14) {
        continue;
      } else if (tinfeas<0) {
        infeas *= -1;
        tinfeas *= -1;
      }
      new_infeas = infeas + dtau*tinfeas;
      if (new_infeas > d->edu) {
        tau1 = casadi_fmax(tau_k, tau_k + (d->edu - infeas)/tinfeas);
        if (tau1 < d->tau) {
          d->tau = tau1;
          du_index = k;
        }
      }
    }
    casadi_axpy(p->qp->nx, casadi_fmin(d->tau - tau_k, dtau), d->tinfeas, d->infeas);
    if (du_index>=0) return du_index;
    tau_k = d->w[j];
    i = d->iw[j];
    if (i<0) break;
    if (!d->neverzero[i]) {
      if (i<p->qp->nx) {
        d->tinfeas[i] -= d->dlam[i];
      } else {
        for (k=at_colind[i-p->qp->nx]; k<at_colind[i-p->qp->nx+1]; ++k) {
          d->tinfeas[at_row[k]] -= d->nz_at[k]*d->dlam[i];
        }
      }
    }
  }
  return du_index;
}
"""
# The same search on crossing times. Each dual error moves on a line in the step length tau,
# v_k(tau) = infeas[k] + tau * tinfeas[k] (infeas holds each line's value at tau = 0 until the
# end), and blocks where it leaves [-edu, edu] outward: its crossing time, kept in sens
# (scratch: qrqp recomputes it before it reads it again). A breakpoint changes the slopes of
# a few errors only; their lines are rebased there and their crossing times recomputed.
_QRQP_DUAL_BLOCKING_BY_CROSSINGS = """\
static casadi_real casadi_qrqp_crossing(casadi_real v0, casadi_real t,
                                        casadi_real edu, casadi_real inf) {
  if (t >= 1e-14) return (edu - v0)/t;
  if (t <= -1e-14) return (edu + v0)/(-t);
  return inf;
}
static casadi_real casadi_qrqp_rebase(struct casadi_qrqp_data* d, casadi_int k,
                                      casadi_real tau, casadi_real dt) {
  casadi_real v;
  v = d->infeas[k] + tau*d->tinfeas[k];
  d->tinfeas[k] -= dt;
  d->infeas[k] = v - tau*d->tinfeas[k];
  d->sens[k] = casadi_qrqp_crossing(d->infeas[k], d->tinfeas[k], d->edu, d->prob->inf);
  return d->sens[k];
}
casadi_int casadi_qrqp_dual_blocking(struct casadi_qrqp_data* d) {
  casadi_int i, n_tau, j, k, du_index;
  casadi_real tau_k, tau_b, m, tau1, t, v;
  const casadi_real* c;
  const casadi_int *at_colind, *at_row;
  const struct casadi_qrqp_prob* p = d->prob;
  at_row = (at_colind = p->sp_at+2) + p->qp->na + 1;
  n_tau = casadi_qrqp_dual_breakpoints(d, d->w, d->iw, d->tau);
  /* An error whose slope no breakpoint changes crosses before the full step only if it is
     past edu there: the others need no crossing time (nor its division) unless rebased. */
  m = p->inf;
  for (k=0; k<p->qp->nx; ++k) {
    t = d->tinfeas[k];
    v = d->infeas[k] + d->tau*t;
    d->sens[k] = (t >= 1e-14 ? v > d->edu : (t <= -1e-14 && -v > d->edu))
      ? casadi_qrqp_crossing(d->infeas[k], t, d->edu, p->inf) : p->inf;
    if (d->sens[k] < m) m = d->sens[k];
  }
  c = d->sens;
  du_index = -1;
  tau_k = 0.;
  for (j=0; j<n_tau; ++j) {
    tau_b = d->w[j];
    if (m < tau_b) {
      /* m is a lower bound (a rebase may have delayed the error that set it): rescan. */
      m = p->inf;
      for (k=0; k<p->qp->nx; ++k) if (c[k] < m) m = c[k];
    }
    tau1 = casadi_fmax(tau_k, m);
    if (m < tau_b && tau1 < d->tau) {
      /* Blocked in this segment, short of the full step: the first error to block, the
         lowest index on a tie. */
      for (k=0; k<p->qp->nx; ++k) {
        if (c[k] < tau_b && casadi_fmax(tau_k, c[k]) == tau1) break;
      }
      d->tau = tau1;
      du_index = k;
      break;
    }
    tau_k = tau_b;
    i = d->iw[j];
    if (i<0) break;
    if (!d->neverzero[i]) {
      if (i<p->qp->nx) {
        m = casadi_fmin(m, casadi_qrqp_rebase(d, i, tau_k, d->dlam[i]));
      } else {
        for (k=at_colind[i-p->qp->nx]; k<at_colind[i-p->qp->nx+1]; ++k) {
          m = casadi_fmin(m, casadi_qrqp_rebase(d, at_row[k], tau_k, d->nz_at[k]*d->dlam[i]));
        }
      }
    }
  }
  casadi_axpy(p->qp->nx, d->tau, d->tinfeas, d->infeas);
  return du_index;
}
"""


def _dual_blocking_by_crossings(source: str) -> str:
    """``source`` with qrqp's dual line search on crossing times; unchanged (and logged) when
    the generated search is not there exactly once.

    The search walks the step's dual breakpoints (where a multiplier would change sign, about
    12 a line search in the N = 20 transients) and, in each segment between two of them,
    moves every dual error and checks it: a pass over all of them per segment. But between
    two breakpoints every error moves on a line, and a breakpoint changes the slopes of the
    few errors its constraint touches. So the first time each error leaves the tolerance is
    computed once (and only for those that would have left it by the full step), a
    breakpoint recomputes it for the errors it touches, and the errors are moved once, to
    the step taken. It blocks at the same step on the same error (ties to the lowest index,
    as the generated pass); the moved errors differ by round-off (one product per error, not
    one per segment).

    Measured: 9.3 -> 4.4 us a line search in the recorded N = 20 transient (28 a solve); the
    recorded N = 20 solves 3-10 % faster with the same solution (to 4e-16), closed loop
    interleaved N = 20 p99 1.66 -> 1.52 ms, N = 4 p99 0.43 -> 0.38 ms, the same inputs."""
    if source.count(_QRQP_DUAL_BLOCKING) != 1:
        log.warning("qrqp's dual line search not found in the generated code: left as generated")
        return source
    return source.replace(_QRQP_DUAL_BLOCKING, _QRQP_DUAL_BLOCKING_BY_CROSSINGS)


def _edit_generated(source: str, var_key: np.ndarray | None = None) -> str:
    """The generated solver's source with its edits (its report, qrqp's dual floor and
    dual line search on crossing times, the arithmetic on zeros it skips and its partial
    refactorization) and, with ``var_key`` (:func:`_stage_keys`), qrqp's KKT columns in stage
    order (:func:`companion.control.kkt_order.stage_ordered_qr`). The zero skip comes first:
    the partial QR is a copy of the edited whole one."""
    edited = _dual_blocking_by_crossings(_floor_dual_blocking(_report_convergence(source)))
    if var_key is not None:
        edited = stage_ordered_qr(edited, var_key)
    return _refactorize_from_change(_skip_zero_work(edited))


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
    compile it (the caller then uses :class:`_NlpsolBackend`).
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
        self.x0 = self.opti.parameter(NX)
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


def _box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mid, half-width) of [lo, hi] with infinite sides replaced by +-1e30."""
    lo = np.maximum(lo, -1e30)
    hi = np.minimum(hi, 1e30)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


_Backend = _NlpsolBackend | _GeneratedBackend | _OptiBackend


class RobustNMPC:
    """Problem P solved every ``delta_s`` (Algorithm 1), with dual mode and a safe fallback.

    ``design`` must come from :func:`companion.control.design.design` (or its file) for the
    same profile numbers: a design made for other numbers (weights, bounds, N, delta, w_bar,
    z*) is refused here with ValueError. ``z_star`` (m) defaults to the design's z*;
    ``desired_yaw_rad`` (NED) orients the target for the real-image constraint. Building and
    compiling happen here, not in the first solve.
    """

    def __init__(
        self,
        config: ControlConfig,
        design: Design,
        z_star: float | None = None,
        desired_yaw_rad: float = 0.0,
        name: str | None = None,
        x_ref: np.ndarray | None = None,
    ):
        self.config = config
        self.design = design
        self.x_ref = np.array(X_REF if x_ref is None else x_ref, dtype=float)
        self.z_star = float(design.inputs.get("z_star", 1.0) if z_star is None else z_star)
        want = fingerprint(design_inputs(config, self.z_star))
        if design.fingerprint != want:
            raise ValueError(
                f"design {design.fingerprint} was made for other profile numbers than this "
                f"control config ({want}): run `companion design --profile ...`"
            )
        self.u_max = config.bounds.u_max
        self._u_min = -self.u_max
        # The input box of a solve, |u - offset| <= u_max (solve(u_offset=)): NMPC inputs
        # the servo sends less a disturbance estimate.
        self._u_lo, self._u_hi = -self.u_max.copy(), self.u_max.copy()
        self._u_offset = np.zeros(NU)
        cfg = config.solver
        hpipm = cfg.method == "sqpmethod" and "hpipm" in (cfg.qpsol, cfg.backup_qpsol)
        self.problem = _Problem(
            config, design, self.z_star, desired_yaw_rad, stage_local=hpipm, x_ref=self.x_ref
        )
        self.layout = self.problem.layout
        solver_name = name or f"nmpc_{cfg.method}_{cfg.qpsol}_n{self.layout.n}"
        if cfg.method == "opti_ipopt":
            self.backend: _Backend = _OptiBackend(self.problem, cfg)
        else:
            self.backend = self._primary(cfg, solver_name)
        self.backup: _NlpsolBackend | None = None
        if cfg.method == "sqpmethod" and cfg.backup_qpsol not in ("none", cfg.qpsol):
            # The primary's QP options (cfg.options["qpsol_options"]) are not the backup's.
            extra = {k: v for k, v in cfg.options.items() if k != "qpsol_options"}
            backup_cfg = replace(cfg, qpsol=cfg.backup_qpsol, rti=False, options=extra)
            self.backup = _NlpsolBackend(
                self.problem, backup_cfg, f"nmpc_{cfg.method}_{cfg.backup_qpsol}_n{self.layout.n}"
            )
        self.rescue: _NlpsolBackend | None = None
        if cfg.ipopt_rescued:
            # Rarely needed, slow but globalized: where full-step SQP cycles (a plan far
            # outside the image under soft rows, a poor guess), IPOPT still converges.
            # max_iter 5 is 100 IPOPT iterations (measured: 25-60 far outside the image).
            rescue_cfg = replace(cfg, method="ipopt", rti=False, max_iter=5, options={})
            self.rescue = _NlpsolBackend(
                self.problem, rescue_cfg, f"nmpc_ipopt_rescue_n{self.layout.n}"
            )
        self._warm_src: _Backend = self.backend
        backup = [(self.backup, False)] if self.backup is not None else []
        rescue = [(self.rescue, False)] if self.rescue is not None else []
        ipopt_first = _ipopt_first(cfg, self.layout.n)  # the rescue exists then
        # The attempts of a solve (backend, from the cold start?), by "warm start available".
        self._plans: dict[bool, tuple[tuple[_Backend, bool], ...]] = {
            False: (*rescue, (self.backend, False), *backup)
            if ipopt_first
            else ((self.backend, False), *backup, *rescue),
            True: ((self.backend, False), (self.backend, True), *backup, *rescue),
        }
        n = self.layout.n
        self._ro_in = np.zeros(NX)
        self._ro_x = np.zeros(NX * (n + 1))
        self._ro_u = np.zeros(NU * n)
        self._ro_e = np.zeros(self.layout.n_vis_slack + self.layout.n_level_slack)
        self._ro_buf, self._ro_trigger = self.problem.rollout.buffer()
        self._ro_buf.set_arg(0, memoryview(self._ro_in))
        self._ro_buf.set_res(0, memoryview(self._ro_x))
        self._ro_buf.set_res(1, memoryview(self._ro_u))
        if self._ro_e.size:
            self._ro_buf.set_res(2, memoryview(self._ro_e))
        self._xi = self.layout.x_flat
        self._ui = self.layout.u_flat
        self._shift_maps_cache = self._shift_maps()
        self._xn = self.layout.x_index(n)
        self._u_last = self.layout.u_index(n - 1)
        self._eps2 = float(design.eps) ** 2
        self._P = np.ascontiguousarray(design.P, dtype=float)
        # The terminal slack a guess needs, max(0, |x_N - xr|_P^2 - eps^2): one rule for the
        # cold start (numpy) and the compiled shift.
        xn = ca.SX.sym("x_n", NX)
        e = xn - self.x_ref
        self._sigma = ca.Function("sigma", [xn], [ca.fmax(0, self._quad(e) - self._eps2)])
        helpers = [self._shift_function(), self._check_function(), self._readout_function()]
        if cfg.jit and cfg.method != "opti_ipopt":
            lib = generated_solver_library(helpers, f"nmpc_helpers_n{n}", cfg.cache_dir)
            if lib is not None:
                helpers = [ca.external(f.name(), str(lib)) for f in helpers]
        shift, check, readout = helpers
        lay = self.layout
        # Around the solver, compiled: on (7,) arrays with cold caches, numpy cost 4-10 us a
        # call, about 30 us a solve in all (measured).
        # The readout's x_0 is the check's x: the state a solve checked first.
        self._check_in = {"x": np.zeros(NX)}
        self._check_out = {"checked": np.zeros(2)}
        self._read_in = {"w": np.zeros(lay.nw), "x0": self._check_in["x"]}
        self._read_out = {
            "xs": np.zeros(NX * (n + 1)),
            "us": np.zeros(NU * n),
            "u0": np.zeros(NU),
            "values": np.zeros(2),
        }
        self._check_buf, self._check_trigger = _bound(check, self._check_in, self._check_out)
        self._read_buf, self._read_trigger = _bound(readout, self._read_in, self._read_out)
        # The shift writes the primary's guess. It reads the last solution where it lies, a
        # binding per backend that can be the warm start's source (the copies cost 5 us a
        # solve with cold caches); a shift of more stages shifts the guess again, copied in.
        sources = (self.backend, self.backup, self.rescue)
        self._shift_bufs = []  # each binding's buffer, which its trigger needs alive
        self._shift_from = {}
        for src in sources:
            if src is not None:
                buf, self._shift_from[src] = _bound(shift, src.res, self.backend.args)
                self._shift_bufs.append(buf)
        self._shift_in = {
            "x": np.zeros(lay.nw),
            "lam_x": np.zeros(lay.nw),
            "lam_g": np.zeros(lay.ng),
        }
        self._shift_buf, self._shift_trigger = _bound(shift, self._shift_in, self.backend.args)
        self._mid_w, self._half_w = _box(self.problem.lbw, self.problem.ubw)
        self._mid_g, self._half_g = _box(self.problem.lbg, self.problem.ubg)
        self._scratch_w = np.empty_like(self._mid_w)
        self._scratch_g = np.empty_like(self._mid_g)
        # The state bounds of a solve: the design's, or the braking envelope's from a state
        # whose braking leaves them (:mod:`envelope`).
        self._design_ub = self.problem.ubw[self._xi].copy()
        self._x_max = design.bounds[0]
        self._h_max = np.asarray(config.bounds.h_max, dtype=float)
        self._relaxed = False
        self._deadline = math.inf
        self._fastest: dict[_Backend, float] = {}  # each backend's shortest run (s)
        self._have_warm = False
        self._t_prev: float | None = None  # time of the plan (the fallback flies it)
        self._t_warm: float | None = None  # time the warm start (_warm_src.res) is for
        self._plan_u: np.ndarray | None = None
        self.warmup()

    def _primary(self, cfg: SolverConfig, name: str) -> _NlpsolBackend | _GeneratedBackend:
        """The generated whole solver where it applies and compiles, else the nlpsol."""
        whole = cfg.jit and cfg.generate_solver and cfg.method == "sqpmethod"
        if whole and cfg.qpsol == "qrqp" and not cfg.rti:
            try:
                return _GeneratedBackend(self.problem, cfg, name)
            except RuntimeError as exc:
                log.warning("%s: the NMPC runs CasADi's sqpmethod instead", exc)
        return _NlpsolBackend(self.problem, cfg, name)

    @property
    def compiled(self) -> bool:
        """True when the solver runs generated, compiled code."""
        return self.backend.compiled

    def warmup(self) -> None:
        """Throw-away solves (primary and backup) so the first real one pays no first-call
        costs; qpOASES prints its banner on first use, hence the silenced stdout."""
        x = self.x_ref.copy()
        x[2] = 1.5
        with _quiet_stdout():
            self.solve(x)
            for spare in (self.backup, self.rescue):
                if spare is None:
                    continue
                self._cold_start(x)
                for key in SHIFTED.values():
                    spare.args[key][:] = self.backend.args[key]
                spare.args["p"][:] = x
                if spare.deadline is not None:
                    spare.deadline.start(self.config.solver.time_limit_s)
                spare.run()
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (e.g. after a pause of the servo)."""
        self._have_warm = False
        self._t_prev = None
        self._t_warm = None
        self._plan_u = None

    # ---------------------------------------------------------------- helpers
    def fallback_input(self, x: np.ndarray) -> np.ndarray:
        """``K (x - xr)`` saturated to U (zero input if x is not finite)."""
        if not np.all(np.isfinite(x)):
            return np.zeros(NU)
        return np.clip(self.design.feedback(x, self.u_max, self.x_ref), self._u_lo, self._u_hi)

    def _fallback(self, x: np.ndarray, steps: int) -> tuple[np.ndarray, str]:
        """The last plan's input for now if it still covers now (the candidate solution of
        Theorem 1's proof), else the saturated local law."""
        plan = self._plan_u
        if plan is not None and 0 <= steps < plan.shape[0]:
            self._plan_u = plan[steps:]
            return np.clip(plan[steps], self._u_lo, self._u_hi), "shifted_plan"
        self._plan_u = None
        if not np.all(np.isfinite(x)):
            return np.zeros(NU), "zero"
        return self.fallback_input(x), "feedback"

    def _rollout_feedback(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal trajectory (N+1, 7), (N, 4) under the saturated local law K (x - xr)."""
        self._ro_in[:] = x
        self._ro_trigger()
        # CasADi stores matrices column-major: column k is x_k (u_k).
        return self._ro_x.reshape(-1, NX).copy(), self._ro_u.reshape(-1, NU).copy()

    def _pack(self, xs: np.ndarray, us: np.ndarray, out: np.ndarray) -> None:
        """Write the trajectory xs (N+1, 7) (x_0 is not a variable) and us (N, 4) into w."""
        out[self._xi] = xs[1:].ravel()
        out[self._ui] = us.ravel()
        self._set_terminal_slack(out)

    def _set_terminal_slack(self, w: np.ndarray) -> None:
        """The terminal penalty's slack in ``w`` (and its hpipm carry): the smallest sigma
        that its x_N satisfies, so a guess is feasible in the terminal row."""
        lay = self.layout
        if lay.has_slack:
            w[lay.slack_index] = float(self._sigma(w[self._xn]))
            if lay.carry:
                w[-1] = w[lay.slack_index]

    def _shift_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Index maps of a one-stage shift: ``new_w = w[map_w]``, ``new_lam_g = lam_g[map_g]``.

        Stage k takes stage k+1; the last stage keeps its input and x_N is recomputed by the
        caller from F(x_N, u_{N-1}); the slack and the end-of-horizon rows stay in place.
        """
        lay = self.layout
        n = lay.n
        map_w = np.arange(lay.nw)
        map_w[self._ui[:-NU]] = self._ui[NU:]  # u_k <- u_{k+1}
        map_w[self._xi[:-NX]] = self._xi[NX:]  # x_k <- x_{k+1}, x_{N-1} <- x_N
        sg = lay.stage_g
        for vs in (lay.vis_slack_index, lay.level_slack_index):
            if vs.stop > vs.start:
                # e_k <- e_{k+1}; the new last stage is the old end of the horizon.
                map_w[vs.start : vs.stop - 1] = np.arange(vs.start + 1, vs.stop)
        map_g = np.arange(lay.ng)
        map_g[: (n - 1) * sg] = np.arange(sg, n * sg)
        return map_w, map_g

    def _shift_function(self) -> ca.Function:
        """(w, lam_x, lam_g) one stage on, as one CasADi function: the previous solution and
        multipliers shifted (``_shift_maps``), the new last stage's input held (``shift_tail``
        ``hold``) or the local law at the old x_N (``local_law``), x_N <- F(x_N, u_{N-1}), the
        terminal slack reset (:meth:`_set_terminal_slack`). Compiled with the solver when it
        is: the same in numpy cost 13 us a solve."""
        lay = self.layout
        map_w, map_g = self._shift_maps_cache
        w = ca.SX.sym("w", lay.nw)
        lam_x = ca.SX.sym("lam_x", lay.nw)
        lam_g = ca.SX.sym("lam_g", lay.ng)
        x_old = w[self._xn.start : self._xn.stop]
        u_n = w[self._u_last.start : self._u_last.stop]
        rows = [w[int(i)] for i in map_w]
        if self.config.solver.shift_tail == "local_law":
            u_n = local_law(self.design.K, x_old, self.x_ref, self.u_max)
            for i in range(NU):
                rows[self._u_last.start + i] = u_n[i]
        x_n = self.problem.F(x_old, u_n)
        for i in range(NX):
            rows[self._xn.start + i] = x_n[i]
        if lay.has_slack:
            sigma = self._sigma(x_n)
            rows[lay.slack_index] = sigma
            if lay.carry:
                rows[-1] = sigma
        return ca.Function(
            f"nmpc_shift_n{lay.n}",
            [w, lam_x, lam_g],
            [ca.vertcat(*rows), lam_x[map_w.tolist()], lam_g[map_g.tolist()]],
            list(SHIFTED),
            [SHIFTED[key] for key in SHIFTED],
        )

    def _check_function(self) -> ca.Function:
        """x (7,) -> (1 if every |x_i| <= MAX_STATE else 0 (NaN fails), |x - xr|_P^2)."""
        x = ca.SX.sym("x", NX)
        ok = ca.SX(1)
        for i in range(NX):
            ok = ca.logic_and(ok, ca.fabs(x[i]) <= MAX_STATE)
        e = x - self.x_ref
        return ca.Function(
            f"nmpc_check_n{self.layout.n}", [x], [ca.vertcat(ok, self._quad(e))], ["x"], ["checked"]
        )

    def _readout_function(self) -> ca.Function:
        """(w, x_0) -> (xs (7, N+1) from x_0, us (4, N), u_0 saturated to U, (|x_N - xr|_P^2,
        the largest visibility slack or 0 (px))), the numbers a result needs from w."""
        lay = self.layout
        w, x0 = ca.SX.sym("w", lay.nw), ca.SX.sym("x0", NX)
        xs = ca.horzcat(x0, ca.reshape(w[self._xi.tolist()], NX, lay.n))
        us = ca.reshape(w[self._ui.tolist()], NU, lay.n)
        u0 = us[:, 0]  # saturated to this solve's input box by _readout
        e = w[self._xn.start : self._xn.stop] - self.x_ref
        vis = lay.vis_slack_index
        slack = ca.fmax(ca.mmax(w[vis.start : vis.stop]), 0) if lay.n_vis_slack else ca.SX(0)
        return ca.Function(
            f"nmpc_readout_n{lay.n}",
            [w, x0],
            [xs, us, u0, ca.vertcat(self._quad(e), slack)],
            ["w", "x0"],
            ["xs", "us", "u0", "values"],
        )

    def _quad(self, e: ca.SX) -> ca.SX:
        """|e|_P^2, symbolic."""
        return ca.bilin(ca.DM(self._P), e, e)

    def _check(self, x: np.ndarray) -> tuple[bool, float]:
        """(``x`` is a finite (7,) state within MAX_STATE, |x - xr|_P^2); leaves x in the
        readout's x_0."""
        if x.size != NX:
            return False, math.nan
        self._check_in["x"][:] = x
        self._check_trigger()
        ok, value = self._check_out["checked"].tolist()
        return ok == 1.0, value

    def _readout(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        """(xs (N+1, 7) from the x_0 last checked, us (N, 4), u_0 saturated to U, |x_N -
        xr|_P^2, largest visibility slack (px, >= 0)) from w (new arrays)."""
        out = self._read_out
        self._read_in["w"][:] = w
        self._read_trigger()
        value, slack = out["values"].tolist()
        # CasADi stores matrices column-major: column k is x_k (u_k).
        xs, us = out["xs"].reshape(-1, NX).copy(), out["us"].reshape(-1, NU).copy()
        return xs, us, np.clip(out["u0"], self._u_lo, self._u_hi), value, slack

    def _shift_warm_start(self, steps: int) -> None:
        """Shift the previous solution and multipliers ``steps`` stages earlier."""
        # The outputs are the primary's guess buffers (x0, lam_x0, lam_g0) themselves.
        self._shift_from[self._warm_src]()
        a = self.backend.args
        for _ in range(steps - 1):
            for key, arr in self._shift_in.items():
                arr[:] = a[SHIFTED[key]]
            self._shift_trigger()

    def _cold_start(self, x: np.ndarray) -> None:
        xs, us = self._rollout_feedback(x)
        self._pack(xs, us, self.backend.args["x0"])
        self.backend.args["x0"][self.layout.soft_slack_index] = self._ro_e
        self.backend.args["lam_x0"][:] = 0.0
        self.backend.args["lam_g0"][:] = 0.0

    def _usable(self, backend: _Backend) -> bool:
        """The backend's last result is finite and within bounds and constraints (tolerances)."""
        # Box [lo, hi] as |v - mid| <= half (infinite sides replaced by a huge half-width);
        # NaN propagates through max and fails the comparison, so no isfinite pass is needed.
        # Preallocated scratch: this runs on every attempt of every solve.
        tw, tg = self._scratch_w, self._scratch_g
        np.subtract(backend.res["x"], self._mid_w, out=tw)
        np.abs(tw, out=tw)
        tw -= self._half_w
        np.subtract(backend.res["g"], self._mid_g, out=tg)
        np.abs(tg, out=tg)
        tg -= self._half_g
        return bool(tw.max() <= BOUND_TOL and tg.max() <= GAP_TOL)

    def _bound_states(self, x: np.ndarray) -> None:
        """Bound x_1..x_N for a solve from ``x``: the design's tightened boxes, widened to the
        braking envelope (:func:`envelope.braking_bounds`) for a start outside them, so that
        it is solved from, not infeasible."""
        c = self.config
        if not outside(x, self._x_max).any():
            if self._relaxed:
                self._write_state_bounds(self._design_ub)
                self._relaxed = False
            return
        b = braking_bounds(x, self.design.bounds, self.z_star, c.delta_s, self._h_max)
        self._write_state_bounds(b[1:].ravel())
        self._relaxed = True

    def _bound_inputs(self, offset: np.ndarray) -> None:
        """|u_k - ``offset``| <= u_max for u_0..u_{N-1} in every backend's arguments (and the
        box :meth:`_usable` checks against), written only when the offset changed."""
        offset = np.asarray(offset, dtype=float).reshape(NU)
        if not np.all(np.isfinite(offset)):
            raise ValueError(f"input offset {offset} is not finite")
        if np.array_equal(offset, self._u_offset):
            return
        self._u_offset = offset.copy()
        self._u_lo, self._u_hi = offset - self.u_max, offset + self.u_max
        lo, hi = np.tile(self._u_lo, self.layout.n), np.tile(self._u_hi, self.layout.n)
        for backend in (self.backend, self.backup, self.rescue):
            if backend is not None:
                backend.args["lbx"][self._ui] = lo
                backend.args["ubx"][self._ui] = hi
        self._mid_w[self._ui] = np.tile(offset, self.layout.n)
        self._half_w[self._ui] = np.tile(self.u_max, self.layout.n)

    def _write_state_bounds(self, ub: np.ndarray) -> None:
        """|x_k| <= ``ub`` (x_1..x_N stacked) in every backend's arguments and in the box
        :meth:`_usable` checks against."""
        for backend in (self.backend, self.backup, self.rescue):
            if backend is not None:
                backend.args["ubx"][self._xi] = ub
                backend.args["lbx"][self._xi] = -ub
        self._mid_w[self._xi] = 0.0
        self._half_w[self._xi] = ub

    def _terminal_value(self, x_n: np.ndarray) -> float:
        e = x_n - self.x_ref
        return float(e @ self._P @ e)

    # ---------------------------------------------------------------- the step
    def solve(
        self,
        x: np.ndarray,
        t_s: float | None = None,
        budget_s: float | None = None,
        u_offset: np.ndarray | None = None,
    ) -> SolveResult:
        """One step of Algorithm 1 from the measured state ``x`` (7,) at time ``t_s`` (s).

        ``budget_s``: wall time (s) the solve may take, at most ``solver.time_limit_s`` (the
        default): no attempt starts after it and IPOPT stops at it (an SQP attempt is bounded
        by its iterations). ``u_offset`` (4,): the input box of this solve is
        ``|u - u_offset| <= u_max`` (the servo sends ``u - u_offset``: a disturbance estimate,
        m/s^2 in V, and 0 for the yaw rate). Never raises: on any failure the result carries
        the fallback input.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        limit = self.config.solver.time_limit_s
        self._deadline = t0 + (limit if budget_s is None else min(budget_s, limit))
        try:
            self._bound_inputs(np.zeros(NU) if u_offset is None else u_offset)
        except ValueError:
            log.exception("bad input offset; solving with none")
            self._bound_inputs(np.zeros(NU))
        try:
            result = self._solve(np.asarray(x, dtype=float).reshape(-1), t_s, t0)
        except Exception as exc:  # the control loop must keep going, whatever happened
            log.exception("NMPC solve raised; using the fallback")
            xx = np.asarray(x, dtype=float).reshape(-1)
            result = self._fallback_result(xx, t_s, t0, SolveStatus.FAILED, repr(exc))
        return replace(result, solve_cpu_s=time.thread_time() - c0)

    def prepare(self, x_next: np.ndarray, t_next_s: float) -> bool:
        """Advance-step warm start, for the time between two solves: solve P from
        ``x_next`` (7,), the state the last plan predicts for ``t_next_s`` (s, the next
        sampling instant), so that the solve at ``t_next_s`` starts from the solution of a
        neighbouring problem (x_0 off by the prediction error only), not from the plan
        shifted one stage. That solve then needs fewer SQP iterations where it counts, on
        the path from frame to setpoint, and still converges to the same tolerance: its
        answer is its own, not this one.

        One attempt of the primary solver from the shifted plan; True when it converged.
        Otherwise the warm start stays the shifted plan. Neither the plan the fallback flies
        nor its time change. Never raises."""
        try:
            return self._prepare(np.asarray(x_next, dtype=float).reshape(-1), float(t_next_s))
        except Exception:
            log.exception("NMPC prepare raised; the next solve starts cold")
            self._have_warm = False
            return False

    def _prepare(self, x: np.ndarray, t_next_s: float) -> bool:
        steps = self._steps_since(t_next_s, self._t_warm)
        if self.config.solver.rti or not self._have_warm or not 1 <= steps <= self.layout.n:
            return False
        is_state, value = self._check(x)
        if not is_state:
            return False
        if self.config.dual_mode and value <= self._eps2:
            return False  # the next step is the local law's: nothing to solve
        self._bound_states(x)
        if self.backend.deadline is not None:
            self.backend.deadline.start(self.config.solver.time_limit_s)
        src = self._warm_src
        saved = {key: src.res[key].copy() for key in SHIFTED}
        self._shift_warm_start(steps)
        self.backend.args["p"][:] = x
        ok, _, _ = self.backend.run()
        if ok:
            self._warm_src = self.backend
            self._t_warm = t_next_s
            return True
        for key, arr in saved.items():
            src.res[key][:] = arr
        return False

    def _fallback_result(
        self,
        x: np.ndarray,
        t_s: float | None,
        t0: float,
        status: SolveStatus,
        message: str,
        iterations: int = 0,
        inside: bool = False,
    ) -> SolveResult:
        """The answer when no plan is usable: the last plan's next input, else K (x - xr)
        saturated (zero for a state that is not a finite (7,))."""
        self._have_warm = False
        steps = self._steps_since(t_s, self._t_prev)
        self._t_prev = t_s
        u, kind = self._fallback(x if x.size == NX else np.full(NX, np.nan), steps)
        return SolveResult(
            u=u,
            x_pred=None,
            u_pred=None,
            status=status,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0,
            in_terminal_set=inside,
            hard_terminal_ok=False,
            used_fallback=True,
            fallback=kind,
            message=message,
            t_s=t_s,
        )

    def _steps_since(self, t_s: float | None, then_s: float | None) -> int:
        """Sampling intervals from ``then_s`` to ``t_s`` (1 when a time is not given)."""
        if t_s is None or then_s is None:
            return 1
        return round((t_s - then_s) / self.config.delta_s)

    def _solve(self, x: np.ndarray, t_s: float | None, t0: float) -> SolveResult:
        is_state, value = self._check(x)
        if not is_state:
            status = SolveStatus.INVALID_INPUT
            return self._fallback_result(x, t_s, t0, status, "state not finite or not (7,)")
        inside = value <= self._eps2
        if inside and self.config.dual_mode:
            xs, us = self._rollout_feedback(x)
            self._have_warm = False
            self._plan_u = None
            return SolveResult(
                u=np.clip(us[0], self._u_lo, self._u_hi),
                x_pred=xs,
                u_pred=us,
                status=SolveStatus.DUAL_MODE,
                iterations=0,
                solve_time_s=time.perf_counter() - t0,
                in_terminal_set=True,
                hard_terminal_ok=self._terminal_value(xs[-1]) <= self._eps2,
                used_fallback=False,
                t_s=t_s,
            )
        self._bound_states(x)
        steps = self._steps_since(t_s, self._t_warm)
        warm = self._have_warm and 0 <= steps <= self.layout.n
        guess = self.backend.args
        if warm:
            if steps > 0:
                self._shift_warm_start(steps)
            else:
                # Same instant again, or prepared for it: the last solution as it is.
                for key, dst in SHIFTED.items():
                    guess[dst][:] = self._warm_src.res[key]
        else:
            self._cold_start(x)
        # Attempts: the primary from the guess, the primary from the local law's rollout (a
        # stale warm start can stall the SQP where a fresh one converges), the backup QP
        # solver, then the IPOPT rescue; a cold start from N = 10 on tries IPOPT first. IPOPT
        # second on every solve was worse: its interior multipliers then warmed the next qrqp
        # solve badly (at N = 20, 25 of 600 solves went to IPOPT at 60-80 ms each, against 4
        # to qpOASES; measured before they were cleaned, below).
        plan = self._plans[warm]
        iters = 0
        ok, status_text, usable = False, "", False
        backend = self.backend
        # A feasible but unconverged iterate (stalled SQP) is kept only if nothing converges.
        spare: tuple[np.ndarray, float, str, _Backend] | None = None
        for i, (backend, cold) in enumerate(plan):
            # No attempt starts that could not end in time even as fast as it ever ran
            # (IPOPT takes milliseconds before its first iteration checks the deadline).
            left = self._deadline - time.perf_counter()
            if i and left < self._fastest.get(backend, 0.0):
                status_text = f"{status_text}; out of time after {i} attempt(s)"
                break
            if backend.deadline is not None:
                backend.deadline.start(left)
            if cold:
                self._cold_start(x)
            a = backend.args
            if backend is not self.backend:
                for key in SHIFTED.values():
                    a[key][:] = guess[key]
            a["p"][:] = x
            t_run = time.perf_counter()
            ok, status_text, more = backend.run()
            took = time.perf_counter() - t_run
            self._fastest[backend] = min(self._fastest.get(backend, took), took)
            iters += max(more, 0)
            # A converged SQP or IPOPT result meets the bounds and constraints to its own
            # tolerance (1e-8), tighter than _usable's; only the others need the check.
            usable = ok or self._usable(backend)
            if usable and (ok or self.config.solver.rti):
                break
            if usable and spare is None:
                spare = (backend.res["x"].copy(), float(backend.res["f"][0]), status_text, backend)
            usable = False
        if usable:
            w = backend.res["x"]
            cost = float(backend.res["f"][0])
            self._warm_src = backend
            if backend is self.rescue:
                # An interior point leaves tiny multipliers on inactive bounds and rows; as a
                # warm start qrqp takes them for active ones and cycles (after IPOPT-first
                # cold starts at N = 20: p99 3.7 -> 11.7 ms and 4 -> 8 backups without this).
                for key in ("lam_x", "lam_g"):
                    lam = backend.res[key]
                    lam[np.abs(lam) < INTERIOR_LAM] = 0.0
        elif spare is not None:
            w, cost, status_text, backend = spare
            ok, usable = False, True
        else:
            w, cost = backend.res["x"], math.nan
        if usable:
            self._t_prev = self._t_warm = t_s
            xs, us, u, terminal_value, slack_px = self._readout(w)
            # An unconverged iterate is no basis for the next warm start.
            self._have_warm = ok or self.config.solver.rti
            self._plan_u = us
            status = SolveStatus.SOLVED if ok else SolveStatus.NOT_CONVERGED
            return SolveResult(
                u=u,
                x_pred=xs,
                u_pred=us,
                status=status,
                iterations=iters,
                solve_time_s=time.perf_counter() - t0,
                in_terminal_set=inside,
                hard_terminal_ok=terminal_value <= self._eps2 + 1e-9,
                used_fallback=False,
                cost=cost,
                message=status_text,
                t_s=t_s,
                solver=backend.label,
                visibility_slack_px=slack_px,
            )
        infeasible = "infeasible" in status_text.lower()
        status = SolveStatus.INFEASIBLE if infeasible else SolveStatus.FAILED
        return self._fallback_result(x, t_s, t0, status, status_text, iters, inside)


def with_solver(config: ControlConfig, **changes: Any) -> ControlConfig:
    """``config`` with some ``solver`` fields replaced (benchmarks and tests)."""
    return replace(config, solver=replace(config.solver, **changes))
