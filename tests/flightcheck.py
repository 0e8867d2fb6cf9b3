"""What every converging flight in the integration tests must show in the SITL's truth."""

from __future__ import annotations

from typing import Any

# The SITL's attitude loop (10-90 % rise 0.14 s) is not in the NMPC's model, whose
# acceleration is instant; the companion flies a 0.45 m/s bound and predicts over the lag, and
# the truth has stayed within 0.5 m/s plus this (see the note on issue 5).
V_TOL = 0.06


def assert_converged_safely(res: Any, in_view: bool = True, v_tol: float = V_TOL) -> None:
    """Converged near the desired pose, features inside X, velocities within 0.5 + V_TOL,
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
