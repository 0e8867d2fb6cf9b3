"""Helpers for the tests of the generated solver's source edits (companion.control.source_edits)."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np
import pytest


def spy_edit(monkeypatch: pytest.MonkeyPatch, module: ModuleType, name: str) -> list[tuple]:
    """Record every call of the edit ``module.name``: (its source, what it returned)."""
    seen: list[tuple] = []
    edit = getattr(module, name)

    def spy(source: str, *args: Any) -> str:
        out = edit(source, *args)
        seen.append((source, out))
        return out

    monkeypatch.setattr(module, name, spy)
    return seen


def assert_same_closed_loop(
    a: Any, b: Any, x0: np.ndarray, steps: int = 25, atol: float | None = 1e-10
) -> int:
    """Solve with two RobustNMPCs along ``b``'s closed loop from ``x0`` (state (7,), V frame):
    each step both solve, in as many iterations, to the same primal solution (bit for bit
    with ``atol=None``). Returns ``a``'s iterations in all."""
    x, iterations = x0, 0
    for k in range(steps):
        ra, rb = a.solve(x, t_s=0.1 * k), b.solve(x, t_s=0.1 * k)
        assert ra.status == rb.status == "solved" and ra.iterations == rb.iterations
        if atol is None:
            np.testing.assert_array_equal(ra.u, rb.u)
            np.testing.assert_array_equal(a.backend.res["x"], b.backend.res["x"])
        else:
            np.testing.assert_allclose(a.backend.res["x"], b.backend.res["x"], atol=atol)
        iterations += ra.iterations
        x = rb.x_pred[1]
    return iterations
