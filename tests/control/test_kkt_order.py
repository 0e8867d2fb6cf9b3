"""qrqp's KKT columns in stage order: the order, its modelled work, and the generated solver
that factorizes in it answering as the one in CasADi's order."""

from __future__ import annotations

import dataclasses
import logging

import casadi as ca
import numpy as np
import pytest
from source_edits import assert_same_closed_loop, spy_edit

from companion.control import design as design_mod
from companion.control import kkt_order
from companion.control import nmpc as nmpc_mod
from companion.control import source_edits as edits
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC, with_solver


def _kkt(a: ca.Sparsity) -> ca.Sparsity:
    """qrqp's KKT pattern for constraint Jacobian pattern ``a`` and a diagonal Hessian."""
    return ca.Sparsity.kkt(ca.Sparsity.diag(a.size2()), a, True, True)


def test_a_chain_is_ordered_stage_by_stage() -> None:
    # Variables u0, x1, u1, x2 (stages 0, 1, 1, 2); rows g0 (u0, x1) and g1 (x1, u1, x2).
    a = ca.Sparsity.triplet(2, 4, [0, 0, 1, 1, 1], [0, 1, 1, 2, 3])
    keys = [0.25, 2.0, 2.25, 4.0]
    order = kkt_order.stage_order(_kkt(a), 4, keys)
    # u0, g0, x1, u1, g1, x2 (the rows are columns 4 and 5).
    assert order.tolist() == [0, 4, 1, 2, 5, 3]
    # A variable outside the stages and a row touching it go last, in index order.
    b = ca.Sparsity.triplet(3, 5, [0, 0, 1, 1, 1, 2, 2], [0, 1, 1, 2, 3, 3, 4])
    order = kkt_order.stage_order(_kkt(b), 5, [*keys, np.inf])
    assert order.tolist() == [0, 5, 1, 2, 6, 3, 4, 7]
    with pytest.raises(ValueError, match="one key per variable"):
        kkt_order.stage_order(_kkt(a), 4, keys[:3])


def test_modelled_work_counts_reflections_and_their_applications() -> None:
    n = 5
    v, r, _, _ = ca.Sparsity.diag(n).qr_sparse(False)
    assert kkt_order.qr_work(v, r).tolist() == [1.0] * n  # nothing to apply
    v, r, _, _ = ca.Sparsity.dense(n, n).qr_sparse(False)
    # Column c: its own reflection (n - c entries), then the c earlier ones (n - i each).
    want = [(n - c) + sum(n - i for i in range(c)) for c in range(n)]
    assert kkt_order.qr_work(v, r).tolist() == want


def test_ordered_factors_are_a_qr_of_the_matrix_in_that_order() -> None:
    """The permuted pattern's V and R hold a QR of a random matrix on it: R's pattern has
    room for the numeric R (numpy's, up to signs) of the columns taken in ``pc``'s order."""
    a = ca.Sparsity.triplet(3, 6, [0, 0, 1, 1, 1, 2, 2], [0, 1, 1, 2, 3, 3, 5])
    kkt = _kkt(a)
    order = kkt_order.stage_order(kkt, 6, [0.25, 2.0, 2.25, 4.0, 4.25, 6.0])
    v, r, prinv, pc = kkt_order.ordered_factors(kkt, order)
    assert sorted(pc.tolist()) == list(range(kkt.size2())) and v.size1() == kkt.size1()
    rng = np.random.default_rng(3)
    m = np.array(ca.DM(kkt, rng.uniform(0.5, 1.5, kkt.nnz())))
    rows = np.argsort(prinv)  # prinv: the factorization's row of each original row
    _, r_num = np.linalg.qr(m[np.ix_(rows, pc)])
    room = np.array(ca.DM(r, 1)) != 0
    assert np.all(np.abs(r_num[~room]) < 1e-12)


@pytest.mark.parametrize("horizon_s", [0.4, 1.0, 2.0], ids=["N4", "N10", "N20"])
def test_stage_order_models_less_work_than_casadis_on_the_paper_problem(
    horizon_s: float, paper_config
) -> None:
    cfg = dataclasses.replace(paper_config, horizon_s=horizon_s)
    problem = RobustNMPC(with_solver(cfg, generate_solver=False, jit=False), design_mod.design(
        cfg, 1.0)).problem  # fmt: skip
    nlp = problem.nlp
    lam = ca.SX.sym("lam", nlp["g"].shape[0])
    h = ca.hessian(nlp["f"] + ca.dot(lam, nlp["g"]), nlp["x"])[0].sparsity()
    kkt = ca.Sparsity.kkt(h + h.T, ca.jacobian(nlp["g"], nlp["x"]).sparsity(), True, True)
    keys = nmpc_mod._stage_keys(problem.layout)
    v, r, _, _ = kkt.qr_sparse(True)  # CasADi's order (AMD), as qrqp computes it
    v2, r2, _, _ = kkt_order.ordered_factors(kkt, kkt_order.stage_order(kkt, keys.size, keys))
    assert kkt_order.qr_work(v2, r2).sum() < 0.9 * kkt_order.qr_work(v, r).sum()
    assert v2.nnz() + r2.nnz() < v.nnz() + r.nnz()


def test_generated_solver_in_stage_order_answers_as_in_casadis_order(
    paper_config, tmp_path, monkeypatch, caplog
) -> None:
    """The edit lands on what this CasADi generates (all five arrays found, four replaced),
    and along a closed loop through active-set changes (N = 10) the solver factorizing in
    stage order takes the same iterations to the same solution, to round-off."""
    cfg = dataclasses.replace(paper_config, horizon_s=1.0)
    design_n = design_mod.design(cfg, 1.0)
    seen = spy_edit(monkeypatch, edits, "stage_ordered_qr")
    with caplog.at_level(logging.WARNING):
        staged = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "stage")), design_n)
    assert len(seen) == 1 and not caplog.records
    source, out = seen[0]
    assert out != source and len(out.splitlines()) != len(source.splitlines())
    monkeypatch.setattr(edits, "stage_ordered_qr", lambda source, keys: source)
    amd = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "amd")), design_n)
    assert_same_closed_loop(staged, amd, S0)


def test_stage_order_leaves_unknown_source_alone(caplog) -> None:
    src = "int main(void) { return 0; }\n"
    with caplog.at_level(logging.WARNING, logger="companion.control.kkt_order"):
        assert kkt_order.stage_ordered_qr(src, np.zeros(3)) == src
    assert any("symbolic QR" in r.message for r in caplog.records)
