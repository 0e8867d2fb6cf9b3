"""What every converging flight in the integration tests must show in the SITL's truth."""

from __future__ import annotations

from typing import Any

# The bound on every true velocity is the paper's 0.5 m/s, exactly: the companion flies a
# 0.45 m/s bound (0.43 vertically) in coordinates where the attitude loop's lag is settled
# (companion.servo.predict_settled). Tests of faults that leave the vehicle uncommanded (a
# cut link) pass a tolerance of their own.
V_TOL = 0.0


def assert_converged_safely(res: Any, in_view: bool = True, v_tol: float = V_TOL) -> None:
    """Converged near the desired pose, features inside X, velocities within 0.5 (+ ``v_tol``),
    commands inside U and (unless ``in_view`` is off) the whole target in the image."""
    assert not res.hung, res.notes
    v = res.verdict
    assert v is not None and v.converged, res.companion
    assert v.final_pose_error_m < 0.10
    for name in ("s1", "s2", "s3", "s4"):
        assert v.min_state_margin_by[name] >= 0.0, v.min_state_margin_by
    for name in ("vx", "vy", "vz"):
        assert v.min_state_margin_by[name] >= -v_tol, v.min_state_margin_by
    assert v.min_input_margin >= -1e-6, v.min_input_margin_by
    if in_view:
        assert v.target_always_in_view, v.min_edge_px
