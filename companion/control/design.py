"""Offline design of the robust NMPC (Remark 1, eqs. (10)-(15)); pure functions, no I/O but JSON.

All vectors are tracking errors ``x^ = x - xr`` in the state space of the IBVS model
(s dimensionless, v^v in m/s, V frame); ``u = (h [m/s^2, V], psidot [rad/s])``.

What is computed (and how):

- K: LQR on the linearization (A, B) of f at (xr, 0), ``u = K x^`` (so K = -R^-1 B^T S).
- P: ``(A_K + kappa I)^T P + P (A_K + kappa I) = -(Q + K^T R K)`` with
  ``kappa = kappa_fraction * (-max Re eig(A_K))`` < -lmax(A_K).
- eps: the largest value with ``K x^ in U`` on ``Omega(eps) = {|x^|_P <= eps}`` -- exact for an
  ellipsoid: ``min_i umax_i / sqrt(K_i P^-1 K_i^T)`` -- also limited so that
  ``xr + Omega(eps)`` stays inside X.
- L: a Lipschitz constant of f in x on X x U **in the P-norm** (the norm the tightening uses):
  ``max |P^1/2 (df/dx) P^-1/2|_2`` over random samples and every vertex of X x U, times a stated
  margin. df/dx is affine in u and independent of x here, so the maximum is attained at a
  vertex; the samples check that claim rather than rely on it.
- margins: ``r_k = (w_P / L)(e^{L k delta} - 1)``, ``w_P = w_bar sqrt(lmax(P))``, and the
  tightened box ``bound_k,i = xmax_i - r_k sqrt((P^-1)_ii)`` (docs/model.md section 6).
- eps_bar: ``2 lmax(P) sqrt(lmax(P)) w_bar / lmin(Q_bar)`` (Theorem 2).
- the conditions (12a), (12b), (12c) and (15) as inequalities ``lhs <= rhs`` with their slack.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from companion.control.config import ControlConfig
from companion.control.model import NU, NX, X_REF, casadi_functions, f_numpy

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Condition:
    """One sufficient condition as ``lhs <= rhs`` (``strict`` means ``<``)."""

    name: str
    text: str
    lhs: float
    rhs: float
    strict: bool = False

    @property
    def holds(self) -> bool:
        return self.lhs < self.rhs if self.strict else self.lhs <= self.rhs

    @property
    def slack(self) -> float:
        """``rhs - lhs``: positive when the condition holds, by how much."""
        return self.rhs - self.lhs


@dataclass(frozen=True)
class Design:
    """The designed quantities the controller loads (arrays are numpy; frames as in the module).

    ``bounds`` (N+1, 7) is the tightened state box |x_i| <= bounds[k, i] at prediction step k
    (k = 0 is the measured state, untightened); ``radii`` (N+1,) the P-norm radii r_k.
    """

    K: np.ndarray
    P: np.ndarray
    eps: float
    eps_u: float
    eps_x: float
    L: float
    L_sampled: float
    L_euclidean: float
    lipschitz_margin: float
    kappa: float
    xi: float
    eps_bar: float
    radii: np.ndarray
    bounds: np.ndarray
    A: np.ndarray
    B: np.ndarray
    conditions: tuple[Condition, ...]
    fingerprint: str
    inputs: dict[str, Any] = field(default_factory=dict)

    def in_terminal_set(self, x: np.ndarray, x_ref: np.ndarray = X_REF) -> bool:
        """``|x - xr|_P <= eps`` for a state x (7,)."""
        e = np.asarray(x, dtype=float) - x_ref
        return bool(e @ self.P @ e <= self.eps**2)

    def feedback(self, x: np.ndarray, u_max: np.ndarray, x_ref: np.ndarray = X_REF) -> np.ndarray:
        """The local law ``u = K (x - xr)`` saturated to U: the dual mode and the fallback."""
        u = self.K @ (np.asarray(x, dtype=float) - x_ref)
        return np.clip(u, -u_max, u_max)


def design_inputs(control: ControlConfig, z_star: float) -> dict[str, Any]:
    """Every profile number the design depends on; its hash keys the design file."""
    return {
        "q_diag": list(control.weights.q_diag),
        "r_diag": list(control.weights.r_diag),
        "x_max": control.bounds.x_max.tolist(),
        "u_max": control.bounds.u_max.tolist(),
        "w_bar": control.w_bar,
        "delta_s": control.delta_s,
        "n_steps": control.n_steps,
        "z_star": z_star,
        "kappa_fraction": control.design.kappa_fraction,
        "lipschitz_samples": control.design.lipschitz_samples,
        "lipschitz_margin": control.design.lipschitz_margin,
        "seed": control.design.seed,
    }


def fingerprint(inputs: dict[str, Any]) -> str:
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def linearize(z_star: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) = (df/dx, df/du) at (xr, 0), from the CasADi model."""
    fns = casadi_functions(z_star, 0.1, 1)
    A = np.array(fns["A"](X_REF, np.zeros(NU)))
    B = np.array(fns["B"](X_REF, np.zeros(NU)))
    return A, B


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """K with u = K x minimizing the infinite-horizon LQR cost (K = -R^-1 B^T S)."""
    S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return -np.linalg.solve(R, B.T @ S)


def lyapunov_p(A_K: np.ndarray, Q_bar: np.ndarray, kappa: float) -> np.ndarray:
    """P solving ``(A_K + kappa I)^T P + P (A_K + kappa I) = -Q_bar`` (Remark 1)."""
    Ak = A_K + kappa * np.eye(A_K.shape[0])
    P = scipy.linalg.solve_continuous_lyapunov(Ak.T, -Q_bar)
    return 0.5 * (P + P.T)


def lyapunov_residual(P: np.ndarray, A_K: np.ndarray, Q_bar: np.ndarray, kappa: float) -> float:
    Ak = A_K + kappa * np.eye(A_K.shape[0])
    return float(np.max(np.abs(Ak.T @ P + P @ Ak + Q_bar)))


def eps_for_inputs(K: np.ndarray, P: np.ndarray, u_max: np.ndarray) -> float:
    """Largest eps with |K x^| <= u_max on Omega(eps).

    Exact for an ellipsoid: ``max_{|x|_P <= eps} K_i x = eps |K_i|_{P^-1}``.
    """
    Pinv = np.linalg.inv(P)
    support = np.sqrt(np.einsum("ij,jk,ik->i", K, Pinv, K))
    return float(np.min(u_max / support))


def eps_for_states(P: np.ndarray, x_max: np.ndarray, x_ref: np.ndarray = X_REF) -> float:
    """Largest eps with xr + Omega(eps) inside the box |x| <= x_max."""
    half = np.sqrt(np.diag(np.linalg.inv(P)))
    room = np.minimum(x_max - x_ref, x_max + x_ref)
    return float(np.min(room / half))


def box_vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """All 2^n vertices of the box [lo, hi], one per column (n, 2^n)."""
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=len(lo)))).T
    return lo[:, None] + corners * (hi - lo)[:, None]


def sample_xu(
    x_max: np.ndarray, u_max: np.ndarray, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform samples of X x U plus every vertex of X x U: (7, m) and (4, m)."""
    rng = np.random.default_rng(seed)
    xs = rng.uniform(-x_max[:, None], x_max[:, None], size=(NX, n))
    us = rng.uniform(-u_max[:, None], u_max[:, None], size=(NU, n))
    bound = np.concatenate([x_max, u_max])
    verts = box_vertices(-bound, bound)
    return np.hstack([xs, verts[:NX]]), np.hstack([us, verts[NX:]])


def lipschitz_p_norm(
    P: np.ndarray, z_star: float, xs: np.ndarray, us: np.ndarray
) -> tuple[float, float]:
    """Largest ``|df/dx|`` over the samples, in the P-norm and in the Euclidean norm."""
    fns = casadi_functions(z_star, 0.1, 1)
    jac = fns["A"].map(xs.shape[1])
    J = np.array(jac(xs, us)).reshape(NX, xs.shape[1], NX).transpose(1, 0, 2)
    S = scipy.linalg.sqrtm(P).real
    S_inv = np.linalg.inv(S)
    norms_p = np.linalg.norm(S @ J @ S_inv, ord=2, axis=(1, 2))
    norms_2 = np.linalg.norm(J, ord=2, axis=(1, 2))
    return float(norms_p.max()), float(norms_2.max())


def sup_f_p_norm(P: np.ndarray, z_star: float, xs: np.ndarray, us: np.ndarray) -> float:
    """xi = sup |f(x, u)|_P over the samples (f is affine in x and in u: max at a vertex)."""
    fx = f_numpy(xs, us, z_star)
    return float(np.sqrt(np.max(np.einsum("in,ij,jn->n", fx, P, fx))))


def tightening(
    P: np.ndarray, L: float, w_bar: float, delta_s: float, n_steps: int, x_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(radii (N+1,), bounds (N+1, 7)): eq. (11) for a box, exact per component."""
    w_p = w_bar * math.sqrt(float(np.max(np.linalg.eigvalsh(P))))
    tau = delta_s * np.arange(n_steps + 1)
    radii = (w_p / L) * np.expm1(L * tau)
    half = np.sqrt(np.diag(np.linalg.inv(P)))
    return radii, x_max[None, :] - radii[:, None] * half[None, :]


def conditions(
    *,
    P: np.ndarray,
    Q: np.ndarray,
    Q_bar: np.ndarray,
    eps: float,
    L: float,
    xi: float,
    w_bar: float,
    delta_s: float,
    horizon_s: float,
    x_max: np.ndarray,
) -> tuple[Condition, ...]:
    """(12a), (12b), (12c) of Theorem 1 and (15) of Theorem 2, each as ``lhs <= rhs``.

    (12b) ``xr + Omega(eps) in X_{T+delta}`` is stated as ``max_i (|xr_i| + eps sqrt(P^-1_ii)
    - bound_i(T+delta)) <= 0``. (15) is the paper's inequality with the eps factors its proof
    carries (the printed form lost them): ``2 w lmaxQ/(L^2 lminP) ((eps L + xi) e^{LT} - eps L
    - L T xi - xi) + 2 eps w e^{LT} < lminQ eps^2 delta / lmaxP``.
    """
    lmax_p = float(np.max(np.linalg.eigvalsh(P)))
    lmin_p = float(np.min(np.linalg.eigvalsh(P)))
    lmax_q = float(np.max(np.linalg.eigvalsh(Q)))
    lmin_q = float(np.min(np.linalg.eigvalsh(Q)))
    lmin_qbar = float(np.min(np.linalg.eigvalsh(Q_bar)))
    T = horizon_s
    eLT = math.exp(L * T)
    c12a = Condition(
        "12a", "L <= sqrt(lmax P) (e^{L delta} - 1)", L, math.sqrt(lmax_p) * math.expm1(L * delta_s)
    )
    w_p = w_bar * math.sqrt(lmax_p)
    r_end = (w_p / L) * math.expm1(L * (T + delta_s))
    half = np.sqrt(np.diag(np.linalg.inv(P)))
    bound_end = x_max - r_end * half
    excess = np.abs(X_REF) + eps * half - bound_end
    c12b = Condition(
        "12b", "xr + Omega(eps) inside X_{T+delta} (worst component)", float(np.max(excess)), 0.0
    )
    c12c = Condition(
        "12c",
        "eps (e^{-delta lmin(Qbar)/(2 lmax P)} - 1) + w_bar e^{LT} <= 0",
        eps * math.expm1(-delta_s * lmin_qbar / (2 * lmax_p)) + w_bar * eLT,
        0.0,
    )
    d1 = (2 * w_bar * lmax_q / (L**2 * lmin_p)) * ((eps * L + xi) * eLT - eps * L - L * T * xi - xi)
    d3 = 2 * eps * w_bar * eLT
    c15 = Condition(
        "15",
        "Delta1 + Delta3 < lmin(Q) eps^2 delta / lmax(P)",
        d1 + d3,
        lmin_q * eps**2 * delta_s / lmax_p,
        strict=True,
    )
    return (c12a, c12b, c12c, c15)


def design(control: ControlConfig, z_star: float) -> Design:
    """Run the whole offline design for a profile (pure; a few hundred ms)."""
    inputs = design_inputs(control, z_star)
    Q = np.diag(control.weights.q_diag)
    R = np.diag(control.weights.r_diag)
    x_max = control.bounds.x_max
    u_max = control.bounds.u_max
    A, B = linearize(z_star)
    K = lqr_gain(A, B, Q, R)
    A_K = A + B @ K
    slowest = float(np.max(np.linalg.eigvals(A_K).real))
    if slowest >= 0:
        raise ValueError(f"A + BK is not Hurwitz (max Re eig = {slowest:.3g})")
    kappa = control.design.kappa_fraction * (-slowest)
    Q_bar = Q + K.T @ R @ K
    P = lyapunov_p(A_K, Q_bar, kappa)
    eps_u = eps_for_inputs(K, P, u_max)
    eps_x = eps_for_states(P, x_max)
    eps = min(eps_u, eps_x)
    xs, us = sample_xu(x_max, u_max, control.design.lipschitz_samples, control.design.seed)
    L_sampled, L_2 = lipschitz_p_norm(P, z_star, xs, us)
    L = control.design.lipschitz_margin * L_sampled
    xi = sup_f_p_norm(P, z_star, xs, us)
    radii, bounds = tightening(P, L, control.w_bar, control.delta_s, control.n_steps, x_max)
    lmax_p = float(np.max(np.linalg.eigvalsh(P)))
    eps_bar = (
        2 * lmax_p * math.sqrt(lmax_p) * control.w_bar / float(np.min(np.linalg.eigvalsh(Q_bar)))
    )
    conds = conditions(
        P=P,
        Q=Q,
        Q_bar=Q_bar,
        eps=eps,
        L=L,
        xi=xi,
        w_bar=control.w_bar,
        delta_s=control.delta_s,
        horizon_s=control.horizon_s,
        x_max=x_max,
    )
    return Design(
        K=K,
        P=P,
        eps=eps,
        eps_u=eps_u,
        eps_x=eps_x,
        L=L,
        L_sampled=L_sampled,
        L_euclidean=L_2,
        lipschitz_margin=control.design.lipschitz_margin,
        kappa=kappa,
        xi=xi,
        eps_bar=eps_bar,
        radii=radii,
        bounds=bounds,
        A=A,
        B=B,
        conditions=conds,
        fingerprint=fingerprint(inputs),
        inputs=inputs,
    )


def to_json(d: Design) -> str:
    """The design file: every quantity the controller loads, plus the report's numbers."""
    doc = {
        "format": FORMAT_VERSION,
        "fingerprint": d.fingerprint,
        "inputs": d.inputs,
        "K": d.K.tolist(),
        "P": d.P.tolist(),
        "eps": d.eps,
        "eps_u": d.eps_u,
        "eps_x": d.eps_x,
        "L": d.L,
        "L_sampled": d.L_sampled,
        "L_euclidean": d.L_euclidean,
        "lipschitz_margin": d.lipschitz_margin,
        "kappa": d.kappa,
        "xi": d.xi,
        "eps_bar": d.eps_bar,
        "radii": d.radii.tolist(),
        "bounds": d.bounds.tolist(),
        "A": d.A.tolist(),
        "B": d.B.tolist(),
        "conditions": [
            {
                "name": c.name,
                "text": c.text,
                "lhs": c.lhs,
                "rhs": c.rhs,
                "strict": c.strict,
                "holds": c.holds,
            }
            for c in d.conditions
        ],
    }
    return json.dumps(doc, indent=1) + "\n"


def from_json(text: str) -> Design:
    doc = json.loads(text)
    if doc.get("format") != FORMAT_VERSION:
        raise ValueError(f"design file format {doc.get('format')!r}, expected {FORMAT_VERSION}")
    arr = np.asarray
    return Design(
        K=arr(doc["K"], dtype=float),
        P=arr(doc["P"], dtype=float),
        eps=float(doc["eps"]),
        eps_u=float(doc["eps_u"]),
        eps_x=float(doc["eps_x"]),
        L=float(doc["L"]),
        L_sampled=float(doc["L_sampled"]),
        L_euclidean=float(doc["L_euclidean"]),
        lipschitz_margin=float(doc["lipschitz_margin"]),
        kappa=float(doc["kappa"]),
        xi=float(doc["xi"]),
        eps_bar=float(doc["eps_bar"]),
        radii=arr(doc["radii"], dtype=float),
        bounds=arr(doc["bounds"], dtype=float),
        A=arr(doc["A"], dtype=float),
        B=arr(doc["B"], dtype=float),
        conditions=tuple(
            Condition(c["name"], c["text"], float(c["lhs"]), float(c["rhs"]), bool(c["strict"]))
            for c in doc["conditions"]
        ),
        fingerprint=str(doc["fingerprint"]),
        inputs=dict(doc["inputs"]),
    )


def save(d: Design, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_json(d), encoding="utf-8")


def load(
    path: str | Path, control: ControlConfig | None = None, z_star: float | None = None
) -> Design:
    """Read a design file; with ``control`` and ``z_star``, refuse one made for other numbers."""
    d = from_json(Path(path).read_text(encoding="utf-8"))
    if control is not None and z_star is not None:
        want = fingerprint(design_inputs(control, z_star))
        if want != d.fingerprint:
            raise ValueError(
                f"design file {path} was made for other profile numbers (fingerprint "
                f"{d.fingerprint}, profile {want}): run `companion design --profile ...`"
            )
    return d


def report(d: Design, control: ControlConfig) -> str:
    """A plain-text report of the design: numbers, margins and the conditions table."""
    lines: list[str] = []
    eig_ak = np.linalg.eigvals(d.A + d.B @ d.K)
    ev_p = np.linalg.eigvalsh(d.P)
    lines.append("Robust NMPC offline design (Remark 1)")
    lines.append(f"  fingerprint        {d.fingerprint}")
    lines.append(
        f"  max Re eig(A+BK)   {eig_ak.real.max():.4f}  (Hurwitz: {eig_ak.real.max() < 0})"
    )
    lines.append(
        f"  kappa              {d.kappa:.4f}  (= {control.design.kappa_fraction} * "
        f"{-eig_ak.real.max():.4f})"
    )
    lines.append(f"  eig(P)             [{ev_p.min():.4g} .. {ev_p.max():.4g}]")
    lines.append(
        f"  eps                {d.eps:.4f}  (inputs: {d.eps_u:.4f}, states: {d.eps_x:.4f};"
        f" paper: 1.4702)"
    )
    lines.append(
        f"  L (P-norm)         {d.L:.4f}  = {d.lipschitz_margin} x sampled max "
        f"{d.L_sampled:.4f} over X x U"
    )
    lines.append(
        f"  L (Euclidean)      {d.L_euclidean:.4f}  (paper: 1.06; not the norm the tightening uses)"
    )
    lines.append(f"  xi = sup|f|_P      {d.xi:.4f}")
    lines.append(
        f"  eps_bar (Thm 2)    {d.eps_bar:.4f}  "
        f"({'inside' if d.eps_bar <= d.eps else 'LARGER than'} Omega(eps))"
    )
    lines.append(f"  w_bar              {control.w_bar:g}  (2-norm of what the model does not see)")
    lines += [
        "  The certificate holds for that w_bar. With servo.disturbance enabled (the",
        "  default) the inputs are sent less the disturbance estimate, and w_bar then bounds",
        "  that estimate's error (the push less what is cancelled), not the wind: a steady",
        "  wind beyond w_bar is covered once the estimate has settled, turbulence only up to it.",
    ]
    lines.append("")
    lines.append("Tightened state bounds |x_i| <= bound (k = prediction step, tau = k delta)")
    names = ["s1", "s2", "s3", "s4", "vx", "vy", "vz"]
    lines.append("  k  tau[s]  r_k(P)  " + "".join(f"{n:>8}" for n in names))
    for k, (r, b) in enumerate(zip(d.radii, d.bounds, strict=True)):
        lines.append(
            f"  {k}  {k * control.delta_s:5.2f}  {r:7.4f} " + "".join(f"{v:8.4f}" for v in b)
        )
    lines.append(
        "  From a state outside X (or a velocity outside its bound) each solve bounds the"
        " components outside,"
    )
    lines.append(
        "  and the image moments their velocity moves, by where braking at 0.8 h_max takes"
        " them instead:"
    )
    lines.append(
        "  the problem stays feasible and the cost brings them in, but none of the guarantees"
        " below hold"
    )
    lines.append("  until the state is inside X again (companion/control/envelope.py).")
    lines.append("")
    lines.append("Sufficient conditions (lhs <= rhs; slack = rhs - lhs)")
    lines.append(f"  {'cond':5} {'holds':6} {'lhs':>12} {'rhs':>12} {'slack':>12}  statement")
    for c in d.conditions:
        lines.append(
            f"  {c.name:5} {'yes' if c.holds else 'NO':6} {c.lhs:12.5g} {c.rhs:12.5g} "
            f"{c.slack:12.5g}  {c.text}"
        )
    failed = [c.name for c in d.conditions if not c.holds]
    if failed:
        lines.append(
            f"  NOTE: condition(s) {', '.join(failed)} do NOT hold for these numbers: the "
            "guarantees of Theorems 1-2 are not established by them."
        )
    else:
        lines.append("  All conditions hold.")
    return "\n".join(lines)
