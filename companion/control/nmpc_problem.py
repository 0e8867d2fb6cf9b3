"""Problem P (eq. (9)) of the robust NMPC built as a CasADi NLP: its layout and bounds.

Decision vector (multiple shooting, stage-wise so structure-exploiting QP solvers see it):
``w = (u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}[, sigma][, e_0..e_N][, l_0..l_N], x_N)`` with x (7,
s and v^v in V), u (4, h in V [m/s^2] and psidot [rad/s]), sigma the terminal penalty's slack,
e_k (px) the soft real-image rows' slacks and l_k (px) the level-room rows'; for hpipm, which
admits no input at stage N, the terminal slack is carried as ``(u_{N-1}, nu), (x_N, sigma)``
with ``nu - sigma = 0`` (and the real-image rows must be hard). The measured state x_0 is the
NLP's parameter ``p``, not a variable fixed by equal bounds: every QP is then 7 rows smaller
(its KKT system 81 -> 74 rows at N = 4: the QPs 20 % faster, same solutions; measured). The
parameter's other part is ``d`` (3, m/s^2 in V), what the vehicle's attitude carries beyond
the NMPC's ``u`` (attitude output: the disturbance estimate the servo sends ``u`` less;
velocity output: the whole push, which the autopilot's loop cancels): the real-image rows tilt
the camera by the attitude of ``u - d`` (in a 1 m/s^2 push the vehicle hovers 6 deg off level,
200 px of the image at f = 2000 px). ``p = (x_0, d)``; d is held at its value in V over the
horizon (a yaw rate of 0.3 rad/s turns it by 0.12 rad over 0.4 s).
Constraints, in order: per stage ``F(x_k, u_k) - x_{k+1} = 0`` (RK4 over delta, ``substeps``)
then the real-image rows of (x_k, u_k) when enabled (``V(x_k, u_k, d) - e_k <= 0``, px) and the
level-room rows of x_k (``VL(x_k, d) - l_k <= 0``, px: in view at the attitude that holds
still in the push, level without one); then those of the end of the horizon
(x_N, u_{N-1}) and the terminal row. A measured state outside X is solved from, not refused;
the tightened boxes of the design file bound x_1..x_N (hard, as U).

Cost: ``delta * sum_k (|x_k - xr|_Q^2 + |u_k|_R^2) + |x_N - xr|_P^2`` (+ ``rho * sigma`` with
the terminal penalty, + ``slack_weight * sum_k e_k`` with soft real-image rows and
``level_slack_weight * sum_k l_k`` with the level-room rows: exact L1 penalties). Terminal
modes: ``penalty`` (``|x_N - xr|_P^2 - eps^2 <= sigma``, sigma >= 0), ``hard``, ``off``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from companion.control import staged
from companion.control import visibility as vis
from companion.control.config import ControlConfig
from companion.control.design import Design
from companion.control.model import NU, NX, X_REF, f_casadi, rk4

ND = 3  # the disturbance estimate in p, after x_0
NP = NX + ND  # the NLP's parameter: (x_0, d)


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
        ds = ca.SX.sym("ds", ND)
        sent = us - ca.vertcat(ds, 0)  # what the vehicle is sent: its attitude's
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
                [xs, us, ds],
                # In pixels at the image edge (the LSE terms are in focal lengths): slacks and
                # multipliers then come out in px and cost per px, of the cost's own scale.
                [
                    self.geometry.f_px
                    * ca.vertcat(*vis.aggregated_terms(xs, sent, self.geometry, z_star, ca, 200.0))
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
            still = -ca.vertcat(ds, 0)  # u = 0: the attitude that holds still (level at d = 0)
            VL = ca.Function(
                "VL",
                [xs, ds],
                [
                    g_level.f_px
                    * ca.vertcat(*vis.aggregated_terms(xs, still, g_level, z_star, ca, 200.0))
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
        D = ca.SX.sym("d", ND)  # the parameter's other part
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
                leq_zero(stage(V, X[k], U[k], D) - E[k], nvis)
            if VL is not None:
                # Also at k = 0 (a constant row there): every stage has the same rows.
                leq_zero(stage(VL, X[k], D) - L[k], nlevel)
            if stage_local and V is not None and k == n - 1:
                # hpipm: every row involves one stage, so the end of the horizon is written
                # on F(x_{N-1}, u_{N-1}) (= x_N when feasible).
                leq_zero(V(x_next, U[k], D), nvis)
        if V is not None and not stage_local:
            leq_zero(stage(V, X[n], U[n - 1], D) - E[n], nvis)
            if VL is not None:
                leq_zero(stage(VL, X[n], D) - L[n], nlevel)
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
        p_all = ca.vertcat(X[0], D)
        self.nlp = {"x": w_all, "p": p_all, "f": J, "g": g_inline}
        self.staged = staged.StagedNLP(w_all, p_all, J, g_all, tuple(calls)) if calls else None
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
        p_in = ca.SX.sym("p", NP)
        xk, d_in = p_in[:NX], p_in[NX:]
        cols_x, cols_u, cols_e = [xk], [], []
        for _ in range(n):
            uk = local_law(design.K, xk, x_ref, u_max)
            if soft:
                cols_e.append(ca.fmax(0, ca.mmax(V(xk, uk, d_in))))
            xk = F(xk, uk)
            cols_x.append(xk)
            cols_u.append(uk)
        if soft:
            cols_e.append(ca.fmax(0, ca.mmax(V(xk, cols_u[-1], d_in))))
        if VL is not None:
            cols_e += [ca.fmax(0, ca.mmax(VL(col, d_in))) for col in cols_x]
        e_out = ca.vertcat(*cols_e) if soft else ca.SX(0, 1)
        self.rollout = ca.Function(
            "rollout", [p_in], [ca.horzcat(*cols_x), ca.horzcat(*cols_u), e_out]
        )


def local_law(K: np.ndarray, x: Any, x_ref: np.ndarray, u_max: np.ndarray) -> Any:
    """``K (x - xr)`` saturated to U on CasADi symbols (the rollout and the shift's new stage)."""
    return ca.fmin(ca.fmax(ca.mtimes(K, x - x_ref), -u_max), u_max)
