"""The ``control:`` profile section as frozen dataclasses (built with ``companion.schema``).

Every bound is named for what it bounds: ``s_max`` (image moments, dimensionless), ``v_max``
(velocity in V, m/s), ``h_max`` (the acceleration input h in V, m/s^2) and ``yaw_rate_max``
(rad/s). The paper's ``umax = (0.3, 2, 2, 2)`` is ``yaw_rate_max: 0.3`` and ``h_max: [2, 2, 2]``
(docs/model.md sections 8 and 9).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from companion.desired import DesiredConfig
from companion.schema import ProfileError, build, check, non_negative, positive, read_document


def _all_positive(why: str = "every entry must be > 0") -> dict[str, Any]:
    return check(lambda v: all(x > 0 for x in v), why)


@dataclass(frozen=True)
class WeightsConfig:
    """Diagonals of the stage weights Q (7, on x - xr) and R (4, on u)."""

    q_diag: tuple[float, float, float, float, float, float, float] = field(
        default=(100.0,) * 7, metadata=_all_positive()
    )
    r_diag: tuple[float, float, float, float] = field(default=(50.0,) * 4, metadata=_all_positive())


@dataclass(frozen=True)
class BoundsConfig:
    """The boxes X = S x V and U: ``|s| <= s_max``, ``|v^v| <= v_max`` (m/s, V),
    ``|h| <= h_max`` (m/s^2, V), ``|psidot| <= yaw_rate_max`` (rad/s)."""

    s_max: tuple[float, float, float, float] = field(
        default=(1.0, 1.0, 4.0, 3.14), metadata=_all_positive()
    )
    v_max: tuple[float, float, float] = field(default=(0.5, 0.5, 0.5), metadata=_all_positive())
    h_max: tuple[float, float, float] = field(default=(2.0, 2.0, 2.0), metadata=_all_positive())
    yaw_rate_max: float = field(default=0.3, metadata=positive())

    @property
    def x_max(self) -> np.ndarray:
        """(7,) state bound, x = (s, v^v)."""
        return np.array(self.s_max + self.v_max)

    @property
    def u_max(self) -> np.ndarray:
        """(4,) input bound, u = (h, psidot)."""
        return np.array((*self.h_max, self.yaw_rate_max))


@dataclass(frozen=True)
class TerminalConfig:
    """Terminal constraint ``|x(T) - xr|_P <= eps``.

    ``penalty``: exact L1 penalty ``penalty_weight * max(0, |x_N - xr|_P^2 - eps^2)`` (the hard
    form is infeasible from the paper's s(0) at T = 0.4 s, docs/model.md section 9); ``hard``: the
    constraint itself; ``off``: neither (the paper's experiment).
    """

    mode: Literal["penalty", "hard", "off"] = "penalty"
    penalty_weight: float = field(default=1.0e3, metadata=positive())


@dataclass(frozen=True)
class SolverConfig:
    """NLP solver of problem P.

    ``method``: ``sqpmethod`` (with ``qpsol``), ``ipopt`` (nlpsol, warm-started, the
    reference kept selectable), ``opti_ipopt`` (CasADi Opti + IPOPT at its default options: the
    paper's set-up, for benchmarks). No ``fatrop``: its structure detection needs x_0 as a
    variable, which this problem keeps as the parameter (a smaller QP); laid out for it, it
    was slower (N = 20: median 0.9-1.1 ms, p99 3-8 ms; sqpmethod/qrqp 0.47 and 4.5 ms).
    ``rti`` limits sqpmethod to one QP per solve (a real-time iteration: faster, but its
    inputs differ from the converged ones).
    ``backup_qpsol``: for sqpmethod, a second QP solver tried when the first fails (qrqp is
    fast but stalls on some indefinite QPs that qpOASES solves); ``none`` disables it.
    ``rescue``: for sqpmethod, ``ipopt`` is tried last when every SQP attempt failed (slow,
    but its line search converges where full-step SQP cycles, e.g. on plans far outside the
    image under soft visibility rows); ``none`` disables it.
    ``max_iter`` bounds the SQP iterations (few: a failing attempt should hand over early),
    ``qp_max_iter`` qrqp's iterations per QP (null: ``200 // N`` below N = 10, 50 at N = 4;
    10 from N = 10 on).
    ``jit`` compiles the problem's functions with gcc (cached under ``cache_dir``); without a
    compiler it falls back to the interpreted path with a logged warning. With ``jit`` and
    ``generate_solver``, sqpmethod with qrqp is generated whole as C (the SQP loop and the QP
    solver too, not only the problem's functions: same iterates, less time per solve); other
    plugins compile only the functions. ``shift_tail``: how the warm start (the last plan
    shifted one stage) fills its new last stage: ``hold`` repeats the last input,
    ``local_law`` applies ``K (x_N - xr)`` saturated to U, the candidate of Theorem 1's proof.
    ``cold_start``: what a solve without a warm start (the first, or after a reset or a
    failure) tries first. ``sqp``: the primary from the local law's rollout, then the backup,
    then IPOPT. ``ipopt``: the IPOPT rescue first (needs ``rescue: ipopt``). ``auto``: ``ipopt``
    from N = 10 on, ``sqp`` below. Full-step SQP with the indefinite exact Hessian does not
    converge from a cold guess at N = 10 or 20 (0 of 8 starts, local-law rollout or hover;
    12-19 ms lost), and qpOASES then took 12.6 ms at N = 10 and 124 ms at N = 20, IPOPT 8-9
    ms. At N = 4 the SQP converged from 5 of 8 starts in 0.7-3 ms, against IPOPT's 4-8 ms
    (measured).
    ``options`` are passed to the CasADi plugin as they are (they override the tuned
    defaults).
    ``time_limit_s``: the hard wall-time limit of a solve (s), every attempt included: no
    attempt starts after it and IPOPT (the rescue, or the method) stops at it; the caller may
    give a smaller one per solve (the companion gives 0.9 delta in wall time). The
    SQP attempts are bounded by ``max_iter`` (and qpOASES by its CPU-time cap, this limit).
    """

    method: Literal["sqpmethod", "ipopt", "opti_ipopt"] = "sqpmethod"
    qpsol: Literal["qrqp", "hpipm", "osqp", "qpoases"] = "qrqp"
    backup_qpsol: Literal["none", "qrqp", "hpipm", "osqp", "qpoases"] = "qpoases"
    rescue: Literal["none", "ipopt"] = "ipopt"
    jit: bool = True
    generate_solver: bool = True
    rti: bool = False
    max_iter: int = field(default=15, metadata=positive())
    qp_max_iter: int | None = field(
        default=None, metadata=check(lambda v: v is None or v > 0, "must be > 0 or null")
    )
    tol: float = field(default=1.0e-8, metadata=positive())
    # hold: with qrqp on the paper's problem local_law made p99 worse (0.49 -> 1.09 ms at
    # N = 4: its QPs then needed more active-set changes); the profiles (qpOASES) use it.
    shift_tail: Literal["hold", "local_law"] = "hold"
    cold_start: Literal["auto", "sqp", "ipopt"] = "auto"
    cache_dir: str = "~/.cache/ibvs-companion/jit"
    options: dict[str, Any] = field(default_factory=dict)
    time_limit_s: float = field(default=0.09, metadata=positive())

    def __post_init__(self) -> None:
        if self.cold_start == "ipopt" and not self.ipopt_rescued:
            raise ProfileError(
                "cold_start", "ipopt needs method: sqpmethod, rescue: ipopt and rti: false"
            )

    @property
    def ipopt_rescued(self) -> bool:
        """An IPOPT rescue backs the solver up (only a full SQP has one)."""
        return self.method == "sqpmethod" and self.rescue == "ipopt" and not self.rti


@dataclass(frozen=True)
class VisibilityCamera:
    """The camera facts the real-image constraint needs (the lead maps the vision CameraModel).

    ``focal_length_m`` lambda and ``pixel_size_m`` give the focal length in pixels;
    ``sensor_px`` = (width, height) of the pixel grid the margin is counted on;
    ``principal_point_px`` = (cx, cy), null = the sensor centre. ``target_points_m`` are the
    target points (m) in NED on the ground plane (x north, y east; z ignored), as in ``target:``;
    ``disc_radius_m`` the radius (m) of each point's disc (``target.disc_radius_m``, 0 for
    points without extent).
    """

    focal_length_m: float = field(metadata=positive())
    pixel_size_m: float = field(metadata=positive())
    sensor_px: tuple[int, int] = field(metadata=_all_positive())
    target_points_m: tuple[tuple[float, ...], ...] = field(
        metadata=check(
            lambda v: len(v) >= 2 and all(len(p) in (2, 3) for p in v),
            "needs >= 2 points of 2 or 3 coordinates",
        )
    )
    principal_point_px: tuple[float, float] | None = None
    disc_radius_m: float = field(default=0.0, metadata=non_negative())

    @property
    def focal_px(self) -> float:
        return self.focal_length_m / self.pixel_size_m

    @property
    def centre_px(self) -> tuple[float, float]:
        if self.principal_point_px is not None:
            return self.principal_point_px
        return (self.sensor_px[0] / 2.0, self.sensor_px[1] / 2.0)


@dataclass(frozen=True)
class VisibilityConfig:
    """Keep every target point inside the *real* image with ``margin_px`` to spare, projected
    through the attitude implied by h at each predicted step (beyond the paper).

    ``camera`` null: :func:`load_control_profile` fills it from the profile's top-level
    ``camera:`` and ``target:`` sections.

    ``soft`` (default): each predicted step's rows may be violated by a slack ``e_k >= 0``
    (px at the image edge) at the cost ``slack_weight * sum_k e_k`` (cost per px), an exact L1
    penalty: as long as ``slack_weight`` exceeds the rows' multipliers the slack is zero
    whenever the hard rows are feasible, and the problem is never infeasible because of what
    the camera sees. ``soft: false`` makes them hard rows. The default 5000 is about 90 times
    the largest multiplier of the hard rows measured from the paper's start (56 per px): far
    from the desired pose the terminal penalty's gradient raises the multipliers, and at 500 a
    start 180 px beyond the window settled into a circling equilibrium that 5000 left.

    ``level_margin_px`` > 0 (needs ``soft``) adds the *level-room* rows: every predicted state
    keeps the target inside the image seen at level attitude with this wider margin, each
    step relaxed by its own slack at ``level_slack_weight`` per px. Braking tilts the camera
    and pushes the target outward; low starts near the edge descended into states from which
    no braking kept it in view, beyond the 0.4 s horizon's sight. The rows are a preference
    (a tenth of the visibility slack's weight), never a relaxation of the real rows.
    """

    enabled: bool = False
    margin_px: float = field(default=20.0, metadata=non_negative())
    camera: VisibilityCamera | None = None
    soft: bool = True
    slack_weight: float = field(default=5000.0, metadata=positive())
    level_margin_px: float = field(default=0.0, metadata=non_negative())
    level_slack_weight: float = field(default=500.0, metadata=positive())

    def __post_init__(self) -> None:
        if self.level_margin_px > 0 and not self.soft:
            raise ProfileError(
                "level_margin_px",
                "needs soft: true (a start inside the level margin would be infeasible)",
            )


@dataclass(frozen=True)
class DesignConfig:
    """Choices of the offline design (Remark 1); see :mod:`companion.control.design`.

    ``kappa_fraction``: kappa = fraction * (-max Re eig(A + BK)), so kappa < -lmax(A_K).
    ``lipschitz_samples`` random points of X x U (plus all vertices) where the P-norm of
    df/dx is evaluated; ``lipschitz_margin`` multiplies the largest value found.
    """

    kappa_fraction: float = field(
        default=0.5, metadata=check(lambda v: 0 < v < 1, "must be in (0, 1)")
    )
    lipschitz_samples: int = field(default=20000, metadata=positive())
    lipschitz_margin: float = field(default=1.05, metadata=check(lambda v: v >= 1, "must be >= 1"))
    seed: int = 0


@dataclass(frozen=True)
class OutputConfig:
    """How (h, psidot) reaches the autopilot: ``attitude`` (SET_ATTITUDE_TARGET, thrust
    normalized as ``hover_thrust * (T/m) / g``) or ``velocity`` (SET_POSITION_TARGET_LOCAL_NED
    with acceleration feed-forward)."""

    mode: Literal["attitude", "velocity"] = "attitude"
    hover_thrust: float = field(
        default=0.5, metadata=check(lambda v: 0 < v < 1, "must be in (0, 1)")
    )


@dataclass(frozen=True)
class ControlConfig:
    """The ``control:`` section. ``horizon_s`` T and ``delta_s`` the sampling interval delta (s);
    ``substeps`` RK4 sub-steps per interval in the prediction; ``w_bar`` the disturbance bound
    (2-norm, units of dx/dt); ``design_file`` the output of ``companion design`` (relative paths
    are relative to the profile file)."""

    design_file: str
    horizon_s: float = field(default=0.4, metadata=positive())
    delta_s: float = field(default=0.1, metadata=positive())
    substeps: int = field(default=2, metadata=positive())
    w_bar: float = field(default=0.015, metadata=non_negative())
    weights: WeightsConfig = field(default_factory=WeightsConfig)
    bounds: BoundsConfig = field(default_factory=BoundsConfig)
    terminal: TerminalConfig = field(default_factory=TerminalConfig)
    dual_mode: bool = True
    solver: SolverConfig = field(default_factory=SolverConfig)
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    design: DesignConfig = field(default_factory=DesignConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self) -> None:
        n = self.horizon_s / self.delta_s
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ProfileError(
                "horizon_s", f"must be a whole number (>= 1) of delta_s, got {self.horizon_s}"
            )

    @property
    def n_steps(self) -> int:
        """N, the number of sampling intervals in the horizon."""
        return round(self.horizon_s / self.delta_s)


def _camera_from_profile(doc: dict[str, Any]) -> VisibilityCamera:
    """Pick the facts of :class:`VisibilityCamera` from the top-level camera/target sections."""
    cam = doc.get("camera")
    tgt = doc.get("target")
    if not isinstance(cam, dict):
        raise ProfileError("camera", "missing (control.visibility.camera is null)")
    if not isinstance(tgt, dict):
        raise ProfileError("target", "missing (control.visibility.camera is null)")
    picked: dict[str, Any] = {}
    for key in ("focal_length_m", "pixel_size_m", "sensor_px"):
        if key not in cam:
            raise ProfileError(f"camera.{key}", "missing (needed by control.visibility)")
        picked[key] = cam[key]
    if "principal_point_px" in cam:
        picked["principal_point_px"] = cam["principal_point_px"]
    if "points_m" not in tgt:
        raise ProfileError("target.points_m", "missing (needed by control.visibility)")
    picked["target_points_m"] = tgt["points_m"]
    if "disc_radius_m" in tgt:
        picked["disc_radius_m"] = tgt["disc_radius_m"]
    return build(VisibilityCamera, picked, "camera")


def control_from_mapping(doc: dict[str, Any]) -> tuple[ControlConfig, DesiredConfig]:
    """Build (control, desired) from a whole profile mapping (see :func:`load_control_profile`)."""
    if not isinstance(doc, dict):
        raise ProfileError("<root>", "profile must be a mapping")
    if "control" not in doc:
        raise ProfileError("control", "missing")
    control = build(ControlConfig, doc["control"], "control")
    desired = build(DesiredConfig, doc.get("desired"), "desired")
    vis = control.visibility
    if vis.enabled and vis.camera is None:
        camera = _camera_from_profile(doc)
        control = replace(control, visibility=replace(vis, camera=camera))
    return control, desired


def load_control_profile(path: str | Path) -> tuple[ControlConfig, DesiredConfig]:
    """Read a YAML profile; return its ``control:`` and ``desired:`` sections.

    ``control.design_file`` is resolved against the profile's directory, so the returned
    config holds an absolute path.
    """
    path = Path(path)
    control, desired = control_from_mapping(read_document(path))
    design_path = Path(control.design_file).expanduser()
    if not design_path.is_absolute():
        design_path = (path.parent / design_path).resolve()
    return replace(control, design_file=str(design_path)), desired
