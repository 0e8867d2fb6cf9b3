"""The disturbance observer in velocity output: it learns the autopilot loop's shortfall."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from companion.control.setpoints import velocity_move
from companion.daemon import Companion
from companion.profile import load_profile

ROOT = Path(__file__).resolve().parents[2]


def test_a_shortfall_of_the_velocity_loop_is_learned_and_forgotten() -> None:
    """A velocity target moves by the NMPC's u; the autopilot's loop makes half of that move
    for 3 s (a slow loop), then all of it. The estimate follows the shortfall and returns to 0
    once the loop keeps up: fed the feed-forward sent instead, every estimate is a fixed point
    and the 3 s left it wound up for good."""
    p = load_profile(ROOT / "config" / "sitl.yaml")
    output = dataclasses.replace(p.control.output, mode="velocity")
    p = dataclasses.replace(p, control=dataclasses.replace(p.control, output=output))
    c = Companion(p)
    c.nmpc = c._build_nmpc()
    delta = p.control.delta_s
    v_max = np.asarray(p.control.bounds.v_max, dtype=float)
    v = np.zeros(3)
    t_us = 1_000_000
    after_slow = None
    for k in range(110):
        c._observe_disturbance(t_us, v)  # yaw 0: V is NED
        u = np.array([0.5 * np.sin(0.7 * k * delta), 0.3, -0.2 * np.cos(k * delta), 0.0])
        c._apply_input(t_us, u, 0.0, v)
        share = 0.5 if k < 30 else 1.0
        v = v + share * velocity_move(u[:3], 0.0, v, delta, v_max) * delta
        t_us += int(delta * 1e6)
        if k == 29:
            after_slow = c._disturbance.estimate
    assert after_slow is not None and abs(after_slow[1]) > 0.05  # the shortfall was seen
    np.testing.assert_allclose(c._disturbance.estimate, 0.0, atol=0.05)
