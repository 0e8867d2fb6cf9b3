"""Robust NMPC of the IBVS model: problem P (eq. (9)) and Algorithm 1, with a safe fallback.

A solve tries, in order: the primary solver from the shifted previous solution, the primary
from the rollout of the local law (a stale guess can stall the SQP), the backup QP solver,
then the IPOPT rescue; a cold start (no warm start) from N = 10 on tries the IPOPT rescue
first (``control.solver.cold_start``). :meth:`RobustNMPC.solve` never raises: when nothing
converges it returns the last plan's next input (Theorem 1's candidate) or ``K (x - xr)``
saturated to U, ``used_fallback=True``.

Problem P and its layout are built in :mod:`companion.control.nmpc_problem`, solved by the
backends of :mod:`companion.control.nmpc_backends` (the generated one edited by
:mod:`companion.control.source_edits`). The names other code imported from here before they
moved are still imported from here (``X as X``); a test that patches one patches the module
that uses it.

Longer than the other modules: :class:`RobustNMPC` is one class whose solve, warm start,
bounds and fallback share its buffers; split, they would reach into one another's state.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from companion.control.config import ControlConfig, SolverConfig
from companion.control.design import Design, design_inputs, fingerprint
from companion.control.envelope import braking_bounds, outside
from companion.control.jit import generated_solver_library
from companion.control.model import NU, NX, X_REF
from companion.control.nmpc_backends import LONG_HORIZON_N as LONG_HORIZON_N
from companion.control.nmpc_backends import (
    _Backend,
    _bound,
    _GeneratedBackend,
    _ipopt_first,
    _NlpsolBackend,
    _OptiBackend,
    _quiet_stdout,
)
from companion.control.nmpc_backends import _nlpsol_options as _nlpsol_options
from companion.control.nmpc_backends import _stage_keys as _stage_keys
from companion.control.nmpc_problem import ND, NP, _Problem, local_law
from companion.control.nmpc_problem import ProblemLayout as ProblemLayout

log = logging.getLogger(__name__)

BOUND_TOL = 1e-6  # IPOPT relaxes bounds by ~1e-8; anything beyond this is a real violation
GAP_TOL = 1e-5
MAX_STATE = 1e3  # beyond this a measured state is garbage, not a state to solve from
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


# The shift's inputs (a solution's entries) and the guess entries it writes from them.
SHIFTED = {"x": "x0", "lam_x": "lam_x0", "lam_g": "lam_g0"}


def _box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mid, half-width) of [lo, hi] with infinite sides replaced by +-1e30."""
    lo = np.maximum(lo, -1e30)
    hi = np.minimum(hi, 1e30)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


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
        self._tilt = np.zeros(ND)  # the rows' tilt offset (p's d), m/s^2 in V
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
        self._ro_in = np.zeros(NP)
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
                self._write_p(spare.args["p"], x)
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
        self._write_p(self._ro_in, x)
        self._ro_trigger()
        # CasADi stores matrices column-major: column k is x_k (u_k).
        return self._ro_x.reshape(-1, NX).copy(), self._ro_u.reshape(-1, NU).copy()

    def _write_p(self, p: np.ndarray, x: np.ndarray) -> None:
        """The NLP's parameter ``p`` (NP,), in place: the measured state ``x`` (7,) and the
        tilt the real-image rows take the attitude of ``u`` less (m/s^2, V; :meth:`solve`)."""
        p[:NX] = x
        p[NX:] = self._tilt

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
        tilt: np.ndarray | None = None,
    ) -> SolveResult:
        """One step of Algorithm 1 from the measured state ``x`` (7,) at time ``t_s`` (s).

        ``budget_s``: wall time (s) the solve may take, at most ``solver.time_limit_s`` (the
        default): no attempt starts after it and IPOPT stops at it (an SQP attempt is bounded
        by its iterations). ``u_offset`` (4,): the input box of this solve is
        ``|u - u_offset| <= u_max`` (the servo sends ``u - u_offset``: a disturbance estimate,
        m/s^2 in V, and 0 for the yaw rate). ``tilt`` (3,): what the vehicle's attitude
        carries beyond u (m/s^2, V): the real-image rows tilt the camera by ``u - tilt``
        (default: the offset's). Never raises: on any failure the result carries the
        fallback input.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        limit = self.config.solver.time_limit_s
        self._deadline = t0 + (limit if budget_s is None else min(budget_s, limit))
        try:
            self._bound_inputs(np.zeros(NU) if u_offset is None else u_offset)
            self._tilt = self._u_offset[:ND] if tilt is None else _finite_tilt(tilt)
        except ValueError:
            log.exception("bad input offset or tilt; solving with none")
            self._bound_inputs(np.zeros(NU))
            self._tilt = np.zeros(ND)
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
        self._write_p(self.backend.args["p"], x)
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
            self._write_p(a["p"], x)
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


def _finite_tilt(tilt: np.ndarray) -> np.ndarray:
    """``tilt`` as a finite (3,) array; ValueError otherwise."""
    out = np.asarray(tilt, dtype=float).reshape(ND)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"tilt {out} is not finite")
    return out.copy()
