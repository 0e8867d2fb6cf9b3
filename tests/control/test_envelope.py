"""The braking envelope: starts outside the state bounds are solved from, and stay feasible."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control import closed_loop as cl
from companion.control.envelope import BRAKE_FRACTION, braking_bounds, outside
from companion.control.model import step_numpy
from companion.control.nmpc import SolveStatus

H_MAX = np.array([2.0, 2.0, 2.0])
DELTA = 0.1


def _bounds(design) -> np.ndarray:
    return design.bounds


def _braking_trajectory(x0: np.ndarray, n: int, z_star: float) -> np.ndarray:
    """The trajectory the envelope is built on, flown on the NMPC's own model (RK4, inputs
    held over each interval): each velocity component braked by BRAKE_FRACTION h_max."""
    xs = [np.asarray(x0, dtype=float)]
    a = BRAKE_FRACTION * H_MAX
    for _ in range(n):
        v = xs[-1][4:7]
        u = np.zeros(4)
        u[:3] = -np.sign(v) * np.minimum(a, np.abs(v) / DELTA)
        xs.append(step_numpy(xs[-1], u, z_star, DELTA, 2))
    return np.array(xs)


states = st.tuples(
    st.floats(-2.5, 2.5),
    st.floats(-2.5, 2.5),
    st.floats(0.3, 8.0),
    st.floats(-3.14, 3.14),
    st.floats(-1.2, 1.2),
    st.floats(-1.2, 1.2),
    st.floats(-1.2, 1.2),
).map(np.array)


@settings(max_examples=300, deadline=None)
@given(x0=states)
def test_the_braking_trajectory_meets_the_envelope(design, x0: np.ndarray) -> None:
    b = braking_bounds(x0, design.bounds, 1.0, DELTA, H_MAX)
    xs = _braking_trajectory(x0, design.bounds.shape[0] - 1, 1.0)
    wide = outside(x0, design.bounds[0])
    # Every widened component admits the braking trajectory; the others keep the design's.
    assert np.all(np.abs(xs[1:, wide]) <= b[1:, wide] + 1e-9)
    np.testing.assert_array_equal(b[:, ~wide], design.bounds[:, ~wide])
    assert np.all(b >= design.bounds)  # never tighter than the design


def test_inside_the_boxes_the_bounds_are_the_designs(design) -> None:
    # Near the s1 bound, moving outward: braking would leave the box, but this is the
    # design's own domain (the fallback answers it), so its bounds stay.
    for x0 in ([0.5, -0.3, 2.0, 0.2, 0.1, -0.1, 0.05], [0.97, 0.2, 2.0, 0.0, -0.4, 0.0, 0.0]):
        x0 = np.array(x0)
        assert not outside(x0, design.bounds[0]).any()
        b = braking_bounds(x0, design.bounds, 1.0, DELTA, H_MAX)
        np.testing.assert_array_equal(b, design.bounds)


def test_a_start_beyond_a_bound_keeps_only_that_component_wide(design) -> None:
    # s1 = 1.08 (the target 1.08 z* off), moving outward at 0.3 m/s.
    x0 = np.array([1.08, 0.2, 2.5, 0.0, -0.3, 0.0, 0.0])
    b = braking_bounds(x0, design.bounds, 1.0, DELTA, H_MAX)
    assert np.all(b[1:, 0] > 1.08)  # where braking takes it: further out first
    np.testing.assert_array_equal(b[:, 1:], design.bounds[:, 1:])
    # A velocity beyond its bound widens it, and the moment it moves.
    x0 = np.array([0.9, 0.2, 2.5, 0.0, -0.7, 0.0, 0.0])
    b = braking_bounds(x0, design.bounds, 1.0, DELTA, H_MAX)
    assert b[1, 4] > 0.7 - 0.16 and b[1, 0] > 0.9
    np.testing.assert_array_equal(b[:, [1, 2, 3, 5, 6]], design.bounds[:, [1, 2, 3, 5, 6]])


# Starts the design's boxes cannot hold (|s1| <= 1, s3 <= 4, |v| <= 0.45): a target seen
# beyond the virtual-image box at 2.5-3 m, a start at 7 m, a vehicle moving at 0.8 m/s.
OUTSIDE = [
    [1.08, 0.4, 3.0, 0.17, 0.0, 0.0, 0.0],
    [0.3, 0.2, 7.0, 0.5, 0.0, 0.0, 0.0],
    [0.5, 0.3, 2.0, 0.0, 0.8, -0.6, 0.5],
    [-1.2, 0.9, 3.5, -0.4, 0.0, 0.3, 0.0],
]


@pytest.mark.parametrize("x0", OUTSIDE)
def test_a_start_outside_the_bounds_is_flown_in(paper_nmpc, paper_config, x0) -> None:
    x0 = np.array(x0)
    paper_nmpc.reset()
    first = paper_nmpc.solve(x0, t_s=0.0)
    assert first.status == SolveStatus.SOLVED and not first.used_fallback, first.message
    paper_nmpc.reset()
    run = cl.simulate(
        paper_nmpc.solve, x0, steps=200, delta_s=DELTA, z_star=1.0, x_max=paper_config.bounds.x_max
    )
    assert not run.used_fallback.any()
    # Each component outside its bound comes in and stays in; the others never leave.
    x_max = paper_config.bounds.x_max
    outside = np.abs(x0) > x_max
    first_in = np.argmax(np.all(np.abs(run.x) <= x_max + 1e-6, axis=1))
    assert np.all(np.abs(run.x[first_in:]) <= x_max + 1e-6)
    assert np.all(np.abs(run.x[:, ~outside]) <= x_max[~outside] + 1e-6)
    np.testing.assert_allclose(run.x[-1], paper_nmpc.x_ref, atol=0.05)
