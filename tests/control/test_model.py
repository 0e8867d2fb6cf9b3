"""The CasADi and numpy forms of f(x, u) are one model (docs/model.md section 4)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.model import (
    NU,
    NX,
    U_REF,
    X_REF,
    casadi_functions,
    f_numpy,
    step_numpy,
)


@pytest.fixture(scope="module")
def fns():
    return casadi_functions(z_star=1.35, dt=0.1, substeps=3)


def test_casadi_and_numpy_agree_on_random_points(fns) -> None:
    rng = np.random.default_rng(1)
    xs = rng.uniform(-3, 3, size=(NX, 200))
    us = rng.uniform(-2, 2, size=(NU, 200))
    batch = f_numpy(xs, us, 1.35)
    for k in range(0, 200, 7):
        np.testing.assert_allclose(
            np.array(fns["f"](xs[:, k], us[:, k])).ravel(), batch[:, k], rtol=1e-13, atol=1e-13
        )


def test_discretizations_agree(fns) -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.uniform(-1, 1, NX)
        u = rng.uniform(-1, 1, NU)
        np.testing.assert_allclose(
            np.array(fns["F"](x, u)).ravel(), step_numpy(x, u, 1.35, 0.1, 3), atol=1e-13
        )


def test_equations_of_spec_section_4() -> None:
    x = np.array([0.3, -0.2, 2.0, 0.1, 0.4, -0.5, 0.2])
    u = np.array([1.0, -1.5, 0.5, 0.25])
    zc = 2.0
    expected = np.array(
        [
            -0.4 / zc + (-0.2) * 0.25,
            0.5 / zc - 0.3 * 0.25,
            -0.2 / zc,
            -0.25,
            0.25 * (-0.5) + 1.0,
            -0.25 * 0.4 - 1.5,
            0.5,
        ]
    )
    np.testing.assert_allclose(f_numpy(x, u, zc), expected, atol=1e-15)


def test_reference_is_an_equilibrium() -> None:
    assert np.all(f_numpy(X_REF, U_REF, 1.0) == 0.0)


def test_rk4_converges_to_the_exact_flow_of_a_constant_input() -> None:
    # With psidot = 0 and constant h the flow is polynomial (cubic in s): RK4 is exact.
    x = np.array([0.5, 0.2, 2.0, 0.1, 0.1, -0.2, 0.3])
    u = np.array([0.4, -0.6, 1.0, 0.0])
    t = 0.1
    v_end = x[4:] + u[:3] * t
    s_end = x[:3] - (x[4:] * t + 0.5 * u[:3] * t**2) / 1.0
    out = step_numpy(x, u, 1.0, t, 1)
    np.testing.assert_allclose(out[4:], v_end, atol=1e-14)
    np.testing.assert_allclose(out[:3], s_end, atol=1e-14)
