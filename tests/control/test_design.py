"""Offline design (Remark 1): K, P, eps, L, tightening and the conditions of Theorems 1-2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control import design as design_mod
from companion.control.model import NU, NX, X_REF, casadi_functions


def test_k_makes_a_plus_bk_hurwitz(design) -> None:
    assert np.max(np.linalg.eigvals(design.A + design.B @ design.K).real) < 0


def test_kappa_is_below_minus_the_largest_eigenvalue(design) -> None:
    lam = np.max(np.linalg.eigvals(design.A + design.B @ design.K).real)
    assert 0 < design.kappa < -lam


def test_p_solves_the_lyapunov_equation(design, profile) -> None:
    control, _ = profile
    Q = np.diag(control.weights.q_diag)
    R = np.diag(control.weights.r_diag)
    Q_bar = Q + design.K.T @ R @ design.K
    A_K = design.A + design.B @ design.K
    assert design_mod.lyapunov_residual(design.P, A_K, Q_bar, design.kappa) < 1e-9
    assert np.min(np.linalg.eigvalsh(design.P)) > 0


def _boundary_samples(P: np.ndarray, eps: float, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(NX, n))
    z /= np.linalg.norm(z, axis=0)
    # x^ = eps P^-1/2 z has |x^|_P = eps exactly.
    L = np.linalg.cholesky(P)  # P = L L^T, |x|_P = |L^T x|
    return eps * np.linalg.solve(L.T, z)


def test_k_x_is_in_u_on_the_boundary_of_omega(design, profile) -> None:
    control, _ = profile
    u_max = control.bounds.u_max
    xh = _boundary_samples(design.P, design.eps, 20000, 3)
    np.testing.assert_allclose(np.einsum("in,ij,jn->n", xh, design.P, xh), design.eps**2)
    assert np.all(np.abs(design.K @ xh) <= u_max[:, None] * (1 + 1e-12))
    # ... and eps is the largest such value: the maximizer of K_i x^ on the ellipsoid
    # (x^ = eps P^-1 K_i^T / |K_i|_{P^-1}) of the binding row reaches the bound exactly.
    Pinv = np.linalg.inv(design.P)
    support = np.sqrt(np.einsum("ij,jk,ik->i", design.K, Pinv, design.K))
    i = int(np.argmin(u_max / support))
    x_star = design.eps * Pinv @ design.K[i] / support[i]
    assert x_star @ design.P @ x_star == pytest.approx(design.eps**2)
    assert design.K[i] @ x_star == pytest.approx(u_max[i], rel=1e-9)
    assert design.K[i] @ (1.01 * x_star) > u_max[i]


def test_omega_keeps_x_in_x(design, profile) -> None:
    control, _ = profile
    xh = _boundary_samples(design.P, design.eps, 20000, 5)
    assert np.all(np.abs(X_REF[:, None] + xh) <= control.bounds.x_max[:, None])


def test_tightened_bounds_shrink_and_equal_the_formula(design, profile) -> None:
    control, _ = profile
    n = control.n_steps
    assert design.bounds.shape == (n + 1, NX)
    assert np.all(np.diff(design.bounds, axis=0) < 0)
    w_p = control.w_bar * math.sqrt(np.max(np.linalg.eigvalsh(design.P)))
    half = np.sqrt(np.diag(np.linalg.inv(design.P)))
    for k in range(n + 1):
        r = w_p / design.L * (math.exp(design.L * k * control.delta_s) - 1)
        np.testing.assert_allclose(design.radii[k], r, rtol=1e-12)
        np.testing.assert_allclose(design.bounds[k], control.bounds.x_max - r * half, rtol=1e-12)
    np.testing.assert_array_equal(design.bounds[0], control.bounds.x_max)


def test_lipschitz_constant_bounds_fresh_samples_in_the_p_norm(design, profile) -> None:
    control, z_star = profile
    x_max, u_max = control.bounds.x_max, control.bounds.u_max
    rng = np.random.default_rng(99)
    f = casadi_functions(z_star, 0.1, 1)["f"]
    S = np.linalg.cholesky(design.P).T  # |v|_P = |S v|
    worst = 0.0
    for _ in range(2000):
        u = rng.uniform(-u_max, u_max)
        x = rng.uniform(-x_max, x_max)
        y = rng.uniform(-x_max, x_max)
        df = np.array(f(x, u)).ravel() - np.array(f(y, u)).ravel()
        worst = max(worst, np.linalg.norm(S @ df) / np.linalg.norm(S @ (x - y)))
    assert worst <= design.L
    assert pytest.approx(design.lipschitz_margin * design.L_sampled) == design.L
    # The Euclidean constant is the paper's number; the P-norm one is larger (docs/model.md 9).
    assert design.L_euclidean == pytest.approx(1.08, abs=0.01)
    assert design.L_sampled > design.L_euclidean


def test_ultimate_bound_formula(design, profile) -> None:
    control, _ = profile
    Q_bar = (
        np.diag(control.weights.q_diag) + design.K.T @ np.diag(control.weights.r_diag) @ design.K
    )
    lmax = np.max(np.linalg.eigvalsh(design.P))
    expected = 2 * lmax * math.sqrt(lmax) * control.w_bar / np.min(np.linalg.eigvalsh(Q_bar))
    assert design.eps_bar == pytest.approx(expected)


def test_conditions_are_reported_with_their_slack(design, profile) -> None:
    control, _ = profile
    names = [c.name for c in design.conditions]
    assert names == ["12a", "12b", "12c", "15"]
    c12a = design.conditions[0]
    assert c12a.lhs == design.L
    lmax = np.max(np.linalg.eigvalsh(design.P))
    assert c12a.rhs == pytest.approx(math.sqrt(lmax) * math.expm1(design.L * control.delta_s))
    text = design_mod.report(design, control)
    for c in design.conditions:
        assert c.name in text
    # Which disturbance the certificate is for: w_bar, and that it bounds the estimate's error.
    assert f"w_bar              {control.w_bar:g}" in text
    assert "w_bar then bounds" in text
    failed = [c.name for c in design.conditions if not c.holds]
    if failed:
        assert "do NOT hold" in text


def test_design_file_round_trip_and_fingerprint(design, profile, tmp_path) -> None:
    control, z_star = profile
    path = tmp_path / "d.json"
    design_mod.save(design, path)
    back = design_mod.load(path, control, z_star)
    np.testing.assert_array_equal(back.K, design.K)
    np.testing.assert_array_equal(back.P, design.P)
    np.testing.assert_array_equal(back.bounds, design.bounds)
    assert back.eps == design.eps and back.L == design.L
    with pytest.raises(ValueError, match="other profile numbers"):
        design_mod.load(path, control, z_star + 0.35)


def test_committed_design_file_matches_the_profile(profile) -> None:
    control, z_star = profile
    committed = design_mod.load(control.design_file, control, z_star)
    fresh = design_mod.design(control, z_star)
    np.testing.assert_allclose(committed.K, fresh.K, rtol=1e-9)
    np.testing.assert_allclose(committed.bounds, fresh.bounds, rtol=1e-9)


def test_inputs_sized(design) -> None:
    assert design.K.shape == (NU, NX) and design.P.shape == (NX, NX)
