"""The column order qrqp factorizes its KKT matrix in: stage by stage (pure functions on
sparsity patterns, and the edit of the generated solver that installs it).

qrqp factorizes the KKT matrix of every QP iteration by a sparse Householder QR whose column
order CasADi chooses by approximate minimum degree (AMD). The multiple-shooting KKT matrix is a
chain of stages, and AMD interleaves them. Ordered stage by stage instead (the variables of
stage k, then the rows that link them to stage k+1, then stage k+1's), the factors fill less,
and the last stages come last: a partial refactorization (:func:`companion.control.
source_edits._refactorize_from_change`) redoes the columns from the first changed one on, and
the bounds that change in a transient are mostly those of the horizon's later stages, where
the tightened state bounds are narrowest (traced at N = 20, t = 0.5 s: 20 of 25 changes in
stages 11-18).

Work is modelled as a Householder QR does it: each column costs its own reflection (the
nonzeros of its column of V) plus one application of every earlier reflection its column of R
names (that reflection's nonzeros). The stage order is installed only where it models less
work than CasADi's.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)


def qr_work(v: ca.Sparsity, r: ca.Sparsity) -> np.ndarray:
    """Modelled work (multiply-adds) of each column of a sparse QR with reflections ``v``
    and upper factor ``r``, in the factorization's column order."""
    v_nnz = np.diff(np.asarray(v.colind()))
    r_colind, r_row = np.asarray(r.colind()), np.asarray(r.row())
    work = v_nnz.astype(float)
    for c in range(r.size2()):
        rows = r_row[r_colind[c] : r_colind[c + 1]]
        work[c] += v_nnz[rows[rows < c]].sum()
    return work


def stage_order(kkt: ca.Sparsity, nx: int, var_key: Sequence[float]) -> np.ndarray:
    """The KKT matrix's columns (variables 0..nx-1, then constraint rows) in stage order.

    ``var_key``: a sort key per variable, 2 k (+ a fraction below 1 to order kinds within
    the stage) for a variable of stage k, inf for one outside the stages. A constraint row is
    placed just before the first stage all its variables have been placed by: key 2 m - 1,
    with m the largest stage among its variables (a dynamics row from stage k to k + 1 goes
    after stage k's variables and before x_{k+1}); rows with an unstaged variable, or none,
    go last. Ties keep the index order."""
    keys = np.asarray(var_key, dtype=float)
    if keys.shape != (nx,):
        raise ValueError(f"need one key per variable ({nx}), got {keys.shape}")
    # The constraint rows' pattern is the KKT matrix's lower-left block (A: rows nx.., columns
    # 0..nx-1).
    colind, row = np.asarray(kkt.colind()), np.asarray(kkt.row())
    # An unstaged variable's rows go last with it (inf: its stage wins every maximum).
    stage = np.where(np.isfinite(keys), np.floor(keys / 2.0), np.inf)
    row_stage = np.full(kkt.size1() - nx, -np.inf)
    for j in range(nx):
        rows = row[colind[j] : colind[j + 1]]
        rows = rows[rows >= nx] - nx
        np.maximum.at(row_stage, rows, stage[j])
    row_key = 2.0 * row_stage - 1.0  # -inf (no variable) or inf (an unstaged one): last
    row_key[~np.isfinite(row_key)] = np.inf
    return np.argsort(np.concatenate([keys, row_key]), kind="stable")


def ordered_factors(
    kkt: ca.Sparsity, order: Sequence[int]
) -> tuple[ca.Sparsity, ca.Sparsity, np.ndarray, np.ndarray]:
    """(V, R, row permutation prinv, column order pc) of the symbolic QR of ``kkt`` with its
    columns taken in ``order``, in the form casadi_qr reads them."""
    order = np.asarray(order, dtype=int)
    permuted = ca.DM(kkt, 1)[:, order.tolist()].sparsity()
    v, r, prinv, pc = permuted.qr_sparse(False)
    return v, r, np.asarray(prinv, dtype=int), order[np.asarray(pc, dtype=int)]


# The symbolic QR qrqp's generated code is given, as CasADi 3.8 generates its set-up.
_SETUP = {
    "at": re.compile(r"  p\.sp_at = (casadi_s\d+);\n"),
    "kkt": re.compile(r"  p\.sp_kkt = (casadi_s\d+);\n"),
    "v": re.compile(r"  p\.sp_v = (casadi_s\d+);\n"),
    "r": re.compile(r"  p\.sp_r = (casadi_s\d+);\n"),
    "prinv": re.compile(r"  p\.prinv = (casadi_s\d+);\n"),
    "pc": re.compile(r"  p\.pc = +(casadi_s\d+);\n"),
}


def _array(source: str, name: str) -> tuple[re.Match[str], np.ndarray] | None:
    m = re.search(rf"static const casadi_int {name}\[(\d+)\] = \s*\{{([^}}]*)\}};", source)
    if m is None:
        return None
    values = np.array([int(v) for v in m.group(2).split(",")], dtype=int)
    return (m, values) if values.size == int(m.group(1)) else None


def _sparsity(values: np.ndarray) -> ca.Sparsity:
    nrow, ncol = int(values[0]), int(values[1])
    return ca.Sparsity(nrow, ncol, values[2 : 3 + ncol].tolist(), values[3 + ncol :].tolist())


def _flat(sp: ca.Sparsity) -> np.ndarray:
    return np.concatenate([[sp.size1(), sp.size2()], sp.colind(), sp.row()]).astype(int)


def _definition(name: str, values: np.ndarray) -> str:
    lines = (", ".join(map(str, values[i : i + 8])) for i in range(0, values.size, 8))
    return f"static const casadi_int {name}[{values.size}] = \n  {{" + ",\n  ".join(lines) + "};"


def stage_ordered_qr(source: str, var_key: Sequence[float]) -> str:
    """``source`` (a generated sqpmethod + qrqp) with qrqp's symbolic QR in stage order
    (:func:`stage_order`) where that models less work than CasADi's own; unchanged (and
    logged) when its set-up is not found as expected, or the problem is not the size of
    ``var_key``. The same QP solution, to round-off (the pivots come in another order)."""
    names, arrays = {}, {}
    for key, pattern in _SETUP.items():
        found = pattern.findall(source)
        # Each array must be qrqp's own: its #define, its definition and this line (A^T's may
        # be shared: it is only read).
        own = len(found) == 1 and (key == "at" or len(re.findall(rf"\b{found[0]}\b", source)) == 3)
        array = _array(source, found[0]) if own else None
        if array is None:
            log.warning("qrqp's symbolic QR not found in the generated code: left as generated")
            return source
        names[key], arrays[key] = found[0], array
    at, kkt = (_sparsity(arrays[k][1]) for k in ("at", "kkt"))
    nx = at.size1()
    if nx != len(var_key) or kkt.size1() != nx + at.size2():
        log.warning("qrqp's symbolic QR is not this problem's: left as generated")
        return source
    v_amd, r_amd = _sparsity(arrays["v"][1]), _sparsity(arrays["r"][1])
    v, r, prinv, pc = ordered_factors(kkt, stage_order(kkt, nx, var_key))
    amd_work, stage_work = qr_work(v_amd, r_amd).sum(), qr_work(v, r).sum()
    # A structurally singular order would need rows beyond the matrix's, which qrqp's work
    # memory does not have.
    if v.size1() != kkt.size1() or stage_work >= amd_work:
        log.info("qrqp keeps CasADi's column order (stage order: %.0f against %.0f)",
                 stage_work, amd_work)  # fmt: skip
        return source
    log.debug("qrqp's KKT QR in stage order: modelled work %.0f, AMD's %.0f", stage_work, amd_work)
    new = {"v": _flat(v), "r": _flat(r), "prinv": prinv, "pc": pc}
    # Replace from the end so that the earlier matches' offsets stay valid.
    for key in sorted(new, key=lambda k: arrays[k][0].start(), reverse=True):
        m = arrays[key][0]
        source = source[: m.start()] + _definition(names[key], new[key]) + source[m.end() :]
    return source
