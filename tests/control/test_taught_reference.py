"""A taught pose that is not centred over the target: the NMPC converges to its features."""

from __future__ import annotations

import numpy as np

from companion.control import closed_loop as cl
from companion.control.model import X_REF
from companion.control.nmpc import RobustNMPC

S0 = np.array([0.881, 0.764, 3.0, 0.174, 0.0, 0.0, 0.0])


def test_the_closed_loop_goes_to_the_taught_features(paper_config, design) -> None:
    x_ref = X_REF.copy()
    x_ref[:2] = (0.08, -0.05)  # taught 8 cm ahead of and 5 cm left of the target's centre
    nmpc = RobustNMPC(paper_config, design, x_ref=x_ref)
    run = cl.simulate(
        nmpc.solve,
        S0,
        steps=120,
        delta_s=paper_config.delta_s,
        z_star=1.0,
        x_max=paper_config.bounds.x_max,
    )
    np.testing.assert_allclose(run.x[-1], x_ref, atol=5e-3)
    assert run.max_x_excess <= 0
    assert not run.used_fallback.any()
    # The local law and the terminal set are centred on the taught state, not on X_REF.
    np.testing.assert_allclose(nmpc.fallback_input(x_ref), 0.0, atol=1e-12)
    assert np.abs(nmpc.fallback_input(X_REF)[:2]).max() > 0.05  # X_REF is off the taught pose
