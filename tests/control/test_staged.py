"""The NLP functions built per stage equal CasADi's own, and the solvers run on them."""

from __future__ import annotations

import dataclasses
import logging

import casadi as ca
import numpy as np
import pytest

from companion.control import nmpc as nmpc_mod
from companion.control import nmpc_backends as backends
from companion.control import staged
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC, with_solver


def _problem(config, design, **kw) -> nmpc_mod._Problem:
    return nmpc_mod._Problem(config, design, 1.0, 0.0, **kw)


def _variants(paper_config, profile):
    control, _ = profile
    vis = control.visibility
    return {
        "paper, terminal penalty": paper_config,
        "terminal hard": dataclasses.replace(
            paper_config, terminal=dataclasses.replace(paper_config.terminal, mode="hard")
        ),
        "terminal off": dataclasses.replace(
            paper_config, terminal=dataclasses.replace(paper_config.terminal, mode="off")
        ),
        "profile: soft real-image and level rows": control,
        "hard real-image rows": dataclasses.replace(
            control, visibility=dataclasses.replace(vis, soft=False, level_margin_px=0.0)
        ),
    }


@pytest.mark.parametrize(
    "method", [("sqpmethod", "qrqp"), ("sqpmethod", "qpoases"), ("ipopt", "qrqp")]
)
def test_staged_functions_equal_casadis_own(paper_config, profile, design, method) -> None:
    """Every function each plugin asks its oracle for (sqpmethod: the Jacobian of f and g and
    the Hessian of the Lagrangian; IPOPT: its triangle, f, g, their gradient and Jacobian),
    on every kind of row the profiles use: same sparsity, same values to round-off."""
    for label, config in _variants(paper_config, profile).items():
        cfg = with_solver(config, method=method[0], qpsol=method[1])
        problem = _problem(cfg, design)
        plugin, opts = nmpc_mod._nlpsol_options(cfg.solver, problem.structure)
        reference = ca.nlpsol("reference", plugin, problem.nlp, opts)
        functions = staged.oracle_functions(problem.staged, reference)
        names = {f.name() for f in functions}
        assert names == {"nlp", *reference.get_function()}, label
        assert staged.max_deviation(functions, reference, seed=3) < 1e-12, label


def test_hpipm_rows_keep_their_calls_inline(paper_config, design) -> None:
    """hpipm's stage-local rows (they nest the model step in the real-image rows) make no
    stage calls: its compiled functions are CasADi's own, without a warning."""
    problem = _problem(paper_config, design, stage_local=True)
    assert problem.staged is None
    assert _problem(paper_config, design).staged is not None


def _toy(g_of, args_of) -> staged.StagedNLP:
    w, p = ca.SX.sym("w", 3), ca.SX.sym("p")
    a = ca.SX.sym("a", 2)
    fn = ca.Function("step", [a], [ca.sin(a) * a[0]])
    out = ca.SX.sym("c", 2)
    call = staged.StageCall(fn, (args_of(w, p),), out)
    return staged.StagedNLP(w, p, ca.sumsqr(w), g_of(w, out), (call,))


def _toy_reference(nlp: staged.StagedNLP) -> ca.Function:
    (call,) = nlp.calls
    g = ca.substitute(nlp.g, call.out, call.function(*call.args))
    opts = {"qpsol": "qrqp", "print_header": False, "print_iteration": False}
    return ca.nlpsol("toy", "sqpmethod", {"x": nlp.w, "p": nlp.p, "f": nlp.f, "g": g}, opts)


def test_a_toy_that_decomposes_equals_its_reference() -> None:
    nlp = _toy(lambda w, c: ca.vertcat(c - w[1:], w[0]), lambda w, p: ca.vertcat(w[0], p))
    reference = _toy_reference(nlp)
    functions = staged.oracle_functions(nlp, reference)
    assert staged.max_deviation(functions, reference) < 1e-14


def test_a_nan_of_its_own_is_a_deviation() -> None:
    nlp = _toy(lambda w, c: ca.vertcat(c - w[1:], w[0]), lambda w, p: ca.vertcat(w[0], p))
    reference = _toy_reference(nlp)
    oracle = reference.oracle()
    args = oracle.mx_in()
    f, g = oracle(*args)
    nan_row = ca.vertcat(g[:2], g[2] * np.nan)
    bad = ca.Function("nlp", args, [f, nan_row], oracle.name_in(), oracle.name_out())
    assert staged.max_deviation([bad], reference) == float("inf")
    both = ca.Function("nlp", args, [f, g], oracle.name_in(), oracle.name_out())
    assert staged.max_deviation([both], reference) == 0.0


@pytest.mark.parametrize(
    ("g_of", "args_of", "reason"),
    [
        # An argument that is not an entry of w or p.
        (lambda w, c: c - w[1:], lambda w, p: ca.vertcat(2 * w[0], p), "entry of w or p"),
        # An output that enters g with a weight other than 1, or nonlinearly.
        (lambda w, c: 2 * c - w[1:], lambda w, p: w[:2], "weight 1"),
        (lambda w, c: c * w[1:], lambda w, p: w[:2], "affine"),
        # One output in two rows.
        (lambda w, c: ca.vertcat(c - w[1:], c[0]), lambda w, p: w[:2], "weight 1"),
    ],
)
def test_what_does_not_decompose_is_refused(g_of, args_of, reason) -> None:
    nlp = _toy(g_of, args_of)
    with pytest.raises(ValueError, match=reason):
        staged.oracle_functions(nlp, _toy_reference(nlp))


def test_the_generated_solver_runs_on_the_staged_oracle(
    paper_config, design, tmp_path, monkeypatch
) -> None:
    """The generated SQP is compiled with the per-stage functions (the oracle's own library
    beside it) and flies the same closed loop as with CasADi's own functions."""
    nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert isinstance(nmpc.backend, nmpc_mod._GeneratedBackend)
    assert len(list(tmp_path.glob("nmpc_sqpmethod_qrqp_n4_oracle_*.so"))) == 1
    monkeypatch.setattr(backends, "_staged_oracle", lambda *args: None)
    plain = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path / "plain")), design)
    assert not list((tmp_path / "plain").glob("*_oracle_*.so"))
    _fly_alike(nmpc, plain)


def test_a_staged_oracle_that_differs_is_not_used(
    paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    monkeypatch.setattr(staged, "max_deviation", lambda *a, **k: 1e-3)
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert any("differ from CasADi's by 1.0e-03" in r.message for r in caplog.records)
    assert nmpc.compiled and not list(tmp_path.glob("*_oracle_*.so"))
    assert nmpc.solve(S0).status == "solved"


def _fly_alike(a: RobustNMPC, b: RobustNMPC, steps: int = 12) -> None:
    x = S0
    for k in range(steps):
        ra, rb = a.solve(x, t_s=0.1 * k), b.solve(x, t_s=0.1 * k)
        assert ra.status == rb.status == "solved"
        np.testing.assert_allclose(ra.u, rb.u, atol=1e-9)
        x = rb.x_pred[1]
