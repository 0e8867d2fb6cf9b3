"""The NLP's derivative functions assembled from the derivatives of one stage.

CasADi derives an NLP's functions (the constraint Jacobian, the Hessian of the Lagrangian) from
the whole expression graph, so their compiled code holds N copies of each stage's derivatives:
at N = 20 the generated solver was 500 KB of code. A controller runs with cold caches (between
two solves the vision and the link run), and fetching that code from memory took half of the
solver's time at N = 4 (measured: 130 us cold against 78 us with only its code warm).

Here each stage function (the model step F, the real-image rows V and VL) is differentiated once,
symbolically as CasADi would, as a function of its own arguments; the NLP functions call those
per stage and gather the nonzeros into the sparsity patterns CasADi derived for the whole NLP,
so the solver sees the same functions (equal to round-off), with one copy of each stage's code.

The NLP comes as :class:`StagedNLP`: ``g`` written over (w, p) and one placeholder symbol per
stage call, ``g`` affine in the placeholders with each call's output entering its own rows with
coefficient 1 (``F(x_k, u_k) - x_{k+1}``, ``V(x_k, u_k) - e_k``), and every call's arguments
entries of w or p. :func:`oracle_functions` raises ValueError for anything else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class StageCall:
    """``function`` (an SX Function of one stage) applied to ``args`` (SX entries of w or p);
    ``out`` is the placeholder symbol that stands for its output in ``StagedNLP.g``."""

    function: ca.Function
    args: tuple[Any, ...]
    out: ca.SX


@dataclass(frozen=True)
class StagedNLP:
    """An NLP min f(w, p) s.t. g(w, p) in [lbg, ubg] with g over (w, p, the calls' outputs)."""

    w: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    calls: tuple[StageCall, ...]


# The functions an nlpsol asks its oracle library for, by output name.
_OUTPUTS = (
    "f",
    "g",
    "grad_f_x",
    "jac_g_x",
    "hess_gamma_x_x",
    "triu_hess_gamma_x_x",
    "grad_gamma_x",
    "grad_gamma_p",
)


def oracle_functions(nlp: StagedNLP, reference: ca.Function) -> list[ca.Function]:
    """``nlp``'s oracle ``nlp`` and every function ``reference`` (an nlpsol of the same NLP)
    uses, with their names, inputs, outputs and sparsity, built from per-stage derivatives:
    what ``reference.generate_dependencies`` would write, to be loaded by
    ``ca.nlpsol(name, plugin, library)``. Raises ValueError when ``nlp`` does not decompose
    (see the module) or ``reference`` asks for an output not built here."""
    parts = _Parts(nlp)
    functions = []
    for name in ("nlp", *reference.get_function()):
        ref = _reference(reference, name)
        unknown = [o for o in ref.name_out() if o not in _OUTPUTS]
        if unknown:
            raise ValueError(f"{name}: no staged form of {unknown}")
        ins = [parts.inputs[i] for i in ref.name_in()]
        outs = [parts.output(o, ref.sparsity_out(i)) for i, o in enumerate(ref.name_out())]
        functions.append(ca.Function(name, ins, outs, ref.name_in(), ref.name_out()))
    return functions


def max_deviation(functions: Sequence[ca.Function], reference: ca.Function, seed: int = 0) -> float:
    """Largest relative difference between ``functions`` and ``reference``'s own at random
    points (multipliers of the size the terminal penalty gives them); inf on a sparsity
    mismatch or a NaN of one alone."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for fn in functions:
        ref = _reference(reference, fn.name())
        for _ in range(2):
            args = [
                rng.normal(size=ref.nnz_in(i)) * (0.3 if ref.name_in(i) in ("x", "p") else 1e3)
                for i in range(ref.n_in())
            ]
            got, want = fn.call(args), ref.call(args)
            for a, b in zip(got, want, strict=True):
                if a.sparsity() != b.sparsity():
                    return float("inf")
                x, y = np.array(a.nonzeros()), np.array(b.nonzeros())
                # NaN where the reference has NaN too is agreement; anywhere else a failure.
                err = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y) / (1 + np.abs(y)))
                if err.size:
                    worst = max(worst, float(np.nan_to_num(err, nan=np.inf).max()))
    return worst


def _reference(solver: ca.Function, name: str) -> ca.Function:
    """``solver``'s own function ``name`` (its oracle for ``nlp``)."""
    return solver.oracle() if name == "nlp" else solver.get_function(name)


@dataclass(frozen=True)
class _Placed:
    """One stage call in the MX functions: the entries of (w, p) it takes (``idx``), the
    rows of g it fills (``rows``), its output, Jacobian and multiplier-weighted Hessian."""

    idx: np.ndarray
    rows: np.ndarray
    out: Any
    jac: Any
    hess: Any


class _Parts:
    """The MX pieces every oracle function is made of."""

    def __init__(self, nlp: StagedNLP):
        w, p = nlp.w, nlp.p
        nw, nwp = w.numel(), w.numel() + p.numel()
        wp = ca.vertcat(w, p)
        outs = [c.out for c in nlp.calls]
        c_all = ca.vertcat(*outs) if outs else ca.SX(0, 1)
        ng = nlp.g.numel()
        # g = g0(w, p) + M c with M a constant 0/1 matrix, one nonzero per column and at most
        # one per row: every call's outputs land on rows of their own.
        m = ca.jacobian(nlp.g, c_all)
        if ca.depends_on(m, ca.vertcat(wp, c_all)):
            raise ValueError("g is not affine in the stage calls' outputs")
        m = ca.evalf(m).full()
        if not (
            np.all(np.isin(m, (0.0, 1.0)))
            and np.all(m.sum(axis=0) == 1)
            and np.all(m.sum(axis=1) <= 1)
        ):
            raise ValueError("a stage call's output does not enter its own rows with weight 1")
        call_rows = np.argmax(m, axis=0)
        g0 = ca.substitute(nlp.g, c_all, ca.SX.zeros(c_all.sparsity()))
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", ng)
        gamma0 = lam_f * nlp.f + ca.dot(lam_g, g0)
        inline = ca.Function(
            "nlp_inline",
            [w, p],
            [nlp.f, ca.gradient(nlp.f, w), g0, ca.jacobian(g0, w)],
        )
        inline_l = ca.Function(
            "nlp_inline_l",
            [w, p, lam_f, lam_g],
            [ca.hessian(gamma0, w)[0], ca.gradient(gamma0, w), ca.gradient(gamma0, p)],
        )

        self.nw, self.nwp = nw, nwp
        mw, mp = ca.MX.sym("x", w.sparsity()), ca.MX.sym("p", p.sparsity())
        mlf, mlg = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
        self.inputs = {"x": mw, "p": mp, "lam_f": mlf, "lam_g": mlg}
        mwp = ca.vertcat(mw, mp)
        self.f, self.grad_f, g0_mx, self.jac0 = inline(mw, mp)
        self.hess0, self.grad_l0_w, self.grad_l0_p = inline_l(mw, mp, mlf, mlg)

        derivs: dict[int, tuple[ca.Function, ca.Function]] = {}
        self.calls: list[_Placed] = []
        first_row = 0
        for call in nlp.calls:
            fn = call.function
            if id(fn) not in derivs:
                derivs[id(fn)] = _stage_derivatives(fn)
            jac_fn, hess_fn = derivs[id(fn)]
            idx = _selection(ca.vertcat(*call.args), wp, nwp)
            rows = call_rows[first_row : first_row + call.out.numel()]
            first_row += call.out.numel()
            args = ca.vertsplit(mwp[idx.tolist()], _offsets(fn))
            out, jac = jac_fn(*args)
            self.calls.append(_Placed(idx, rows, out, jac, hess_fn(*args, mlg[rows.tolist()])))
        self.g = _assemble(
            ca.Sparsity.dense(ng, 1),
            [[(c.out, c.rows, [0]) for c in self.calls], [(g0_mx, range(ng), [0])]],
        )

    def output(self, name: str, sp: ca.Sparsity) -> Any:
        if name == "f":
            return self.f
        if name == "g":
            return _fit(self.g, sp)
        if name == "grad_f_x":
            return _fit(self.grad_f, sp)
        if name == "jac_g_x":
            blocks = [(c.jac, c.rows, c.idx) for c in self.calls]
            return _assemble(sp, [blocks, [(self.jac0, range(sp.size1()), range(self.nw))]])
        if name in ("hess_gamma_x_x", "triu_hess_gamma_x_x"):
            layers = [[(c.hess, c.idx, c.idx) for c in group] for group in self._disjoint()]
            return _assemble(sp, [*layers, [(self.hess0, range(self.nw), range(self.nw))]])
        # The Lagrangian's gradient, w (grad_gamma_x) or p (grad_gamma_p) part.
        lam_g = self.inputs["lam_g"]
        shift = 0 if name == "grad_gamma_x" else self.nw
        size = self.nw if name == "grad_gamma_x" else self.nwp - self.nw
        layers = [
            [(ca.mtimes(c.jac.T, lam_g[c.rows.tolist()]), c.idx - shift, [0]) for c in group]
            for group in self._disjoint()
        ]
        inline = self.grad_l0_w if name == "grad_gamma_x" else self.grad_l0_p
        layers.append([(inline, range(size), [0])])
        return _fit(_assemble(ca.Sparsity.dense(size, 1), layers), sp)

    def _disjoint(self) -> list[list[_Placed]]:
        """The calls in groups whose arguments do not overlap (F, V and VL of one stage share
        x_k): within a group, their Hessian blocks and gradients never add up."""
        groups: list[tuple[set[int], list[_Placed]]] = []
        for call in self.calls:
            used = set(call.idx.tolist())
            for taken, members in groups:
                if not taken & used:
                    taken |= used
                    members.append(call)
                    break
            else:
                groups.append((used, [call]))
        return [members for _, members in groups]


def _stage_derivatives(fn: ca.Function) -> tuple[ca.Function, ca.Function]:
    """(args -> (out, d out / d args), (args, mu) -> d^2 (mu' out) / d args^2) of a stage
    function, symbolic (the same expressions CasADi derives from the whole NLP)."""
    args = fn.sx_in()
    out = fn.call(args)[0]
    z = ca.vertcat(*args)
    mu = ca.SX.sym("mu", out.numel())
    jac = ca.Function(f"{fn.name()}_jac", args, [out, ca.jacobian(out, z)])
    hess = ca.Function(f"{fn.name()}_hess", [*args, mu], [ca.hessian(ca.dot(mu, out), z)[0]])
    return jac, hess


def _offsets(fn: ca.Function) -> list[int]:
    sizes = [fn.nnz_in(i) for i in range(fn.n_in())]
    return [0, *np.cumsum(sizes).tolist()]


def _selection(args: ca.SX, wp: ca.SX, n: int) -> np.ndarray:
    """Indices into ``wp`` of the entries ``args`` picks; ValueError unless it only picks."""
    try:
        pick = ca.Function("pick", [wp], [args])
    except RuntimeError as exc:  # free symbols: an argument built from another call
        raise ValueError("a stage call's argument is not an entry of w or p") from exc
    idx = np.rint(np.array(pick(np.arange(n))).ravel()).astype(int)
    probe = np.random.default_rng(0).normal(size=n)
    if not (
        np.all((idx >= 0) & (idx < n)) and np.array_equal(pick(probe).full().ravel(), probe[idx])
    ):
        raise ValueError("a stage call's argument is not an entry of w or p")
    return idx


def _assemble(sp: ca.Sparsity, layers: Sequence[Sequence[tuple[Any, Any, Any]]]) -> Any:
    """The MX matrix of sparsity ``sp`` that sums ``layers``; a layer is a list of blocks
    (matrix, rows, cols) placed at those target rows and columns, not overlapping. Entries a
    block puts outside ``sp`` (the other triangle, the entries of p) are left out; each layer
    is one indexed copy of its blocks' nonzeros."""
    rows_t = np.array(sp.row())
    cols_t = np.repeat(np.arange(sp.size2()), np.diff(sp.colind()))
    total = None
    for layer in layers:
        sources, at, offset = [], {}, 0
        for block, rows, cols in layer:
            bs = block.sparsity()
            rows, cols = list(rows), list(cols)
            b_cols = np.repeat(np.arange(bs.size2()), np.diff(bs.colind()))
            for q, (r, c) in enumerate(zip(bs.row(), b_cols, strict=True)):
                key = (rows[r], cols[c])
                if 0 <= key[0] < sp.size1() and 0 <= key[1] < sp.size2():
                    if key in at:
                        raise ValueError(f"blocks of one layer overlap at {key}")
                    at[key] = offset + q
            if bs.nnz():
                sources.append(ca.vec(block.nz[:]))
                offset += bs.nnz()
        if not at:
            continue
        # The last entry: a (dense) zero, for the gaps; a structural one would drop them.
        values = ca.vertcat(*sources, ca.MX.zeros(1, 1))
        pick = [at.get((int(r), int(c)), offset) for r, c in zip(rows_t, cols_t, strict=True)]
        gathered = values[pick]
        total = gathered if total is None else total + gathered
    if total is None:
        total = ca.MX.zeros(sp.nnz(), 1)
    return ca.sparsity_cast(total, sp)


def _fit(x: Any, sp: ca.Sparsity) -> Any:
    return x if x.sparsity() == sp else ca.project(x, sp)
