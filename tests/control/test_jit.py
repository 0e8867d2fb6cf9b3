"""Code generation: compiled once, reused from the cache, and optional."""

from __future__ import annotations

import logging

import numpy as np

from companion.control import jit
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC, with_solver


def test_compiled_library_is_cached(paper_config, design, tmp_path) -> None:
    cfg = with_solver(paper_config, cache_dir=str(tmp_path))
    a = RobustNMPC(cfg, design)
    libs = sorted(tmp_path.glob("*.so"))
    # The solver, its backup, the IPOPT rescue and the warm-start shift.
    assert a.compiled and len(libs) == 4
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
