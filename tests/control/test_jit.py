"""Code generation: compiled once, reused from the cache, and optional."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from companion.control import design as design_mod
from companion.control import jit
from companion.control import nmpc as nmpc_mod
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC, with_solver


def test_compiled_library_is_cached(paper_config, design, tmp_path) -> None:
    cfg = with_solver(paper_config, cache_dir=str(tmp_path))
    a = RobustNMPC(cfg, design)
    libs = sorted(tmp_path.glob("*.so"))
    # The solver and its per-stage oracle, its backup, the IPOPT rescue and the warm-start
    # shift.
    assert a.compiled and len(libs) == 5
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
    seen: list[tuple[str, str]] = []
    floor = nmpc_mod._floor_dual_blocking

    def spy(source: str) -> str:
        out = floor(source)
        seen.append((source, out))
        return out

    monkeypatch.setattr(nmpc_mod, "_floor_dual_blocking", spy)
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    assert len(seen) == 1 and not caplog.records
    source, out = seen[0]
    anchor = nmpc_mod._QRQP_EDU
    assert source.count(anchor) == 1
    assert f"{anchor}\n  {nmpc_mod._QRQP_EDU_FLOOR}" in out
    assert out.replace(f"\n  {nmpc_mod._QRQP_EDU_FLOOR}", "") == source
    assert nmpc.solve(S0).status == "solved"


def test_dual_floor_leaves_unknown_source_alone(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        assert nmpc_mod._floor_dual_blocking("int main(void) { return 0; }\n") == (
            "int main(void) { return 0; }\n"
        )
    assert any("line search" in r.message for r in caplog.records)


def test_generated_qrqp_refactorizes_from_the_first_changed_column(
    paper_config, design, tmp_path, monkeypatch, caplog
) -> None:
    """Every anchor of the partial refactorization is in what this CasADi generates, and the
    solver built with it answers bit for bit as the one refactorizing whole, along a closed
    loop through active-set changes (N = 10: its QPs change bounds one at a time)."""
    seen: list[str] = []
    edit = nmpc_mod._refactorize_from_change

    def spy(source: str) -> str:
        out = edit(source)
        seen.append(out)
        return out

    cfg = with_solver(
        dataclasses.replace(paper_config, horizon_s=1.0), cache_dir=str(tmp_path / "partial")
    )
    design10 = design_mod.design(cfg, 1.0)
    monkeypatch.setattr(nmpc_mod, "_refactorize_from_change", spy)
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        partial = RobustNMPC(cfg, design10)
    assert len(seen) == 1 and not caplog.records
    assert seen[0].count("casadi_qr_from(") == 2 and "= NAN;" in seen[0]
    monkeypatch.setattr(nmpc_mod, "_refactorize_from_change", lambda source: source)
    whole = RobustNMPC(with_solver(cfg, cache_dir=str(tmp_path / "whole")), design10)
    x = S0
    for k in range(25):
        a, b = partial.solve(x, t_s=0.1 * k), whole.solve(x, t_s=0.1 * k)
        assert a.status == b.status == "solved" and a.iterations == b.iterations
        np.testing.assert_array_equal(a.u, b.u)
        x = b.x_pred[1]


def test_partial_refactorization_leaves_unknown_source_alone(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="companion.control.nmpc"):
        assert nmpc_mod._refactorize_from_change("int main(void) { return 0; }\n") == (
            "int main(void) { return 0; }\n"
        )
    assert any("factorization" in r.message for r in caplog.records)


def test_generated_solver_reports_a_nan_iterate_as_failed(paper_config, design, tmp_path) -> None:
    """CasADi's norms skip NaN (fmax): without the report's check a NaN guess came back
    as converged, NaN inputs and all."""
    nmpc = RobustNMPC(with_solver(paper_config, cache_dir=str(tmp_path)), design)
    backend = nmpc.backend
    assert isinstance(backend, nmpc_mod._GeneratedBackend)
    backend.args["p"][:] = S0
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
    monkeypatch.setattr(nmpc_mod, "_LAM_P_COPY", "no such line")
    with pytest.raises(RuntimeError, match="lam_p"):
        nmpc_mod._report_convergence("int main(void) { return 0; }\n")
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
