"""Code generation: compiled once, reused from the cache, and optional."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from source_edits import assert_same_closed_loop, spy_edit

from companion.control import design as design_mod
from companion.control import jit
from companion.control import nmpc as nmpc_mod
from companion.control import source_edits as edits
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC, with_solver


def test_compiled_library_is_cached(paper_config, design, tmp_path) -> None:
    cfg = with_solver(paper_config, cache_dir=str(tmp_path))
    a = RobustNMPC(cfg, design)
    libs = sorted(tmp_path.glob("*.so"))
    # The solver and its per-stage oracle, its backup, the IPOPT rescue, the warm-start
    # shift and the solvers' deadline.
    assert a.compiled and len(libs) == 6
    mtimes = [p.stat().st_mtime_ns for p in libs]
    b = RobustNMPC(cfg, design)
    assert b.compiled and sorted(tmp_path.glob("*.so")) == libs
    assert [p.stat().st_mtime_ns for p in libs] == mtimes  # reused, not rebuilt
    np.testing.assert_allclose(a.solve(S0).u, b.solve(S0).u)


def test_missing_compiler_falls_back_with_a_warning(
    paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    monkeypatch.setattr(jit, "compiler", lambda: None)
    cfg = with_solver(paper_config, cache_dir=str(tmp_path))
    with caplog.at_level(logging.WARNING, logger="companion.control.jit"):
        nmpc = RobustNMPC(cfg, design)
    assert not nmpc.compiled
    assert any("compiler" in r.message for r in caplog.records)
    ref = RobustNMPC(paper_config, design)
    np.testing.assert_allclose(nmpc.solve(S0).u, ref.solve(S0).u, atol=1e-10)


def test_failing_compiler_falls_back(paper_config, design, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(jit, "compiler", lambda: "false")  # exits 1 without output
    nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert not nmpc.compiled
    assert nmpc.solve(S0).status == "solved"


def test_generated_qrqp_line_search_gets_its_dual_floor(
    paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    """The anchor of the round-off fix is in what this CasADi generates, and the edit lands
    right after it (a CasADi that moved it would leave qrqp cycling, only logged)."""
    seen = spy_edit(monkeypatch, edits, "_floor_dual_blocking")
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert len(seen) == 1 and not caplog.records
    source, out = seen[0]
    anchor = edits._QRQP_EDU
    assert source.count(anchor) == 1
    assert f"{anchor}\n  {edits._QRQP_EDU_FLOOR}" in out
    assert out.replace(f"\n  {edits._QRQP_EDU_FLOOR}", "") == source
    assert nmpc.solve(S0).status == "solved"


def test_dual_floor_leaves_unknown_source_alone(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        assert edits._floor_dual_blocking("int main(void) { return 0; }\n") == (
            "int main(void) { return 0; }\n"
        )
    assert any("line search" in r.message for r in caplog.records)


@pytest.mark.parametrize("horizon_s", [0.4, 1.0], ids=["N4", "N10"])
def test_generated_qrqp_refactorizes_from_the_first_changed_column(
    horizon_s: float, paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    """Every anchor of the partial refactorization and the zero skip is in what this CasADi
    generates, and the solver built with them answers bit for bit as the one rebuilding and
    refactorizing whole, along a closed loop through active-set changes (N = 10: its QPs
    change bounds one at a time) and singular steps (N = 4: its cold start factorizes the
    transposed KKT matrix, measured)."""
    cfg = with_solver(
        dataclasses.replace(paper_config, horizon_s=horizon_s), cache_dir=str(tmp_path / "partial")
    )
    design_n = design_mod.design(cfg, 1.0)
    seen = spy_edit(monkeypatch, edits, "_refactorize_from_change")
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        partial = RobustNMPC(cfg, design_n)
    assert len(seen) == 1 and not caplog.records
    out = seen[0][1]
    assert out.count("casadi_qr_from(") == 2 and out.count("kkt_compare") == 5
    assert out.count("if (alpha != 0) {") == 2 and out.count("if (alpha == 0) continue;") == 1
    monkeypatch.setattr(edits, "_refactorize_from_change", lambda source: source)
    monkeypatch.setattr(edits, "_skip_zero_work", lambda source: source)
    whole = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "whole")), design_n)
    assert_same_closed_loop(partial, whole, S0, atol=None)


@pytest.mark.parametrize("horizon_s", [0.4, 1.0], ids=["N4", "N10"])
def test_dual_line_search_on_crossing_times_answers_as_the_generated_one(
    horizon_s: float, paper_config, tmp_path, monkeypatch, caplog
) -> None:
    """The generated dual line search is found and replaced, and along a closed loop through
    active-set changes and singular steps the solver searching on crossing times takes the
    same iterations to the same solution, to round-off (it moves the dual errors once, not
    once a segment)."""
    cfg = dataclasses.replace(paper_config, horizon_s=horizon_s)
    design_n = design_mod.design(cfg, 1.0)
    seen = spy_edit(monkeypatch, edits, "_dual_blocking_by_crossings")
    with caplog.at_level(logging.WARNING):
        lines = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "lines")), design_n)
    assert len(seen) == 1 and not caplog.records
    source, out = seen[0]
    assert source.count(edits._QRQP_DUAL_BLOCKING) == 1
    assert out.count("casadi_qrqp_rebase(") == 3 and edits._QRQP_DUAL_BLOCKING not in out
    monkeypatch.setattr(edits, "_dual_blocking_by_crossings", lambda source: source)
    segments = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "segments")), design_n)
    assert assert_same_closed_loop(lines, segments, S0) > 50


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        ("_refactorize_from_change", "factorization"),
        ("_skip_zero_work", "sensitivity"),
        ("_dual_blocking_by_crossings", "dual line search"),
    ],
)
def test_qrqp_edits_leave_unknown_source_alone(edit: str, says: str, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        assert getattr(edits, edit)("int main(void) { return 0; }\n") == (
            "int main(void) { return 0; }\n"
        )
    assert any(says in r.message for r in caplog.records)


def test_generated_solver_reports_a_nan_iterate_as_failed(paper_config, design, tmp_path) -> None:
    """CasADi's norms skip NaN (fmax): without the report's check a NaN guess came back
    as converged, NaN inputs and all."""
    nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    backend = nmpc.backend
    assert isinstance(backend, nmpc_mod._GeneratedBackend)
    backend.args["p"][: S0.size] = S0
    backend.args["x0"][:] = 0.0
    backend.args["x0"][3] = np.nan
    ok, message, _ = backend.run()
    assert not ok and "nan" in message
    nmpc.reset()
    res = nmpc.solve(S0)
    assert res.status == "solved" and res.iterations > 0 and np.all(np.isfinite(res.u))


def test_generated_solver_without_its_report_line_runs_sqpmethod(
    paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    """Another CasADi's generator (the lam_p line not found): CasADi's sqpmethod with
    compiled functions, warned, never a solver whose success cannot be read. Along a closed
    loop it answers as the generated solver does, whose report counts the same iterations."""
    ref = RobustNMPC(paper_config, design)
    assert isinstance(ref.backend, nmpc_mod._GeneratedBackend)
    monkeypatch.setattr(edits, "_LAM_P_COPY", "no such line")
    with pytest.raises(RuntimeError, match="lam_p"):
        edits._report_convergence("int main(void) { return 0; }\n")
    with caplog.at_level(logging.WARNING):
        nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert isinstance(nmpc.backend, nmpc_mod._NlpsolBackend) and nmpc.compiled
    assert any("sqpmethod instead" in r.message for r in caplog.records)
    x, iters = S0, []
    for k in range(15):
        a, b = nmpc.solve(x, t_s=0.1 * k), ref.solve(x, t_s=0.1 * k)
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(a.u, b.u, atol=1e-8)
        iters.append((a.iterations, b.iterations))
        x = b.x_pred[1]
    assert all(i == j for i, j in iters) and sum(i for i, _ in iters) > 15
