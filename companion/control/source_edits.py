"""Edits of the generated sqpmethod + qrqp C source (its convergence report and qrqp's
speed-ups), each a string replacement anchored on the code CasADi 3.8 generates."""

from __future__ import annotations

import logging

import numpy as np

from companion.control.kkt_order import stage_ordered_qr
from companion.control.nmpc_problem import NP

# The NMPC's one logger, as before these edits had a module of their own: its name is what
# logging set-ups and the tests filter on.
log = logging.getLogger("companion.control.nmpc")


# The generated sqpmethod returns no statistics, and with calc_lam_p off it copies its lam_p
# output onto itself; that slot then carries the loop's own convergence figures.
_LAM_P_COPY = f"if (d_nlp.lam_p) casadi_copy(d_nlp.lam_p, {NP}, d_nlp.lam_p);"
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
    refactorization) and, with ``var_key``
    (:func:`companion.control.nmpc_backends._stage_keys`), qrqp's KKT columns in stage
    order (:func:`companion.control.kkt_order.stage_ordered_qr`). The zero skip comes first:
    the partial QR is a copy of the edited whole one."""
    edited = _dual_blocking_by_crossings(_floor_dual_blocking(_report_convergence(source)))
    if var_key is not None:
        edited = stage_ordered_qr(edited, var_key)
    return _refactorize_from_change(_skip_zero_work(edited))
