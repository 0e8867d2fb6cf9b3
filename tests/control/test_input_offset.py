"""The NMPC's input box moved by a disturbance estimate (offset-free servo)."""

from __future__ import annotations

import numpy as np

from companion.control.nmpc import SolveStatus


def test_the_nmpc_input_box_moves_with_the_offset(paper_nmpc, paper_config) -> None:
    # At rest on the reference in a disturbance d, the servo sends u - d: the NMPC answers
    # u = 0 (its model has no disturbance), and its box |u - d| <= u_max allows beyond U.
    x = paper_nmpc.x_ref.copy()
    x[2] = 1.4  # outside the terminal set: a solve
    d = np.array([1.5, -1.0, 0.5, 0.0])
    paper_nmpc.reset()
    plain = paper_nmpc.solve(x, 0.0)
    paper_nmpc.reset()
    shifted = paper_nmpc.solve(x, 0.0, u_offset=d)
    assert shifted.status == SolveStatus.SOLVED
    u_max = paper_config.bounds.u_max
    assert np.all(shifted.u_pred <= u_max + d + 1e-6) and np.all(shifted.u_pred >= d - u_max - 1e-6)
    # Plain, h3 brakes the descent at its bound 2; shifted, up to 2.5 (sent: 2.0).
    assert plain.u[2] <= u_max[2] + 1e-9 and shifted.u[2] > u_max[2]
    paper_nmpc.reset()
    paper_nmpc.solve(x, 0.0)  # back to no offset for the other tests
