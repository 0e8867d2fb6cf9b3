"""A whole companion profile: every section the daemon needs, checked before anything starts.

``load_profile`` reads the YAML once per section loader, validates every section (a bad value
raises :class:`ProfileError` naming the dotted key) and refuses unknown top-level sections, so a
typo never silently falls back to a default.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from companion.control.config import ControlConfig, load_control_profile
from companion.desired import DesiredConfig
from companion.estimation.disturbance import DisturbanceConfig
from companion.estimation.velocity_aid import VelocityAidConfig
from companion.link.config import LinkConfig, load_link_config
from companion.schema import ProfileError, build, non_negative, positive, read_document
from companion.supervisor.config import SupervisorConfig
from companion.vision.config import CameraModel, TargetModel, VisionConfig, load_vision_profile

SECTIONS = ("camera", "target", "desired", "vision", "control", "link", "supervisor", "servo")
FOREIGN = ("sitl",)  # the simulator's own section, shared in the SITL profile


@dataclass(frozen=True)
class ServoConfig:
    """Profile section ``servo``: the control loop around the NMPC.

    ``predict_latency``: bring s from the frame's capture time to the solve time with the
    autopilot's velocity estimate and yaw over the frame's age
    (:func:`companion.servo.bridge_features`); then hand the NMPC the state in the coordinates where
    the inner loops' lags are settled, ``actuation_delay_s`` ahead
    (:func:`companion.servo.predict_settled`): the NMPC plans from where the vehicle will be
    when its new command acts, counting the velocity still stored in the tilt and the thrust.
    The horizontal acceleration follows h as ``1 / (1 + T1 s + T2 s^2)`` with T1 =
    ``attitude_lag_s`` (s: the tilt step response's mean delay, the area between step and
    response) and T2 = ``attitude_lag_t2_s2`` (s^2: T1^2 minus the response's second moment,
    the integral of t (1 - y(t)); 0 = a first-order lag): the attitude loop is of second
    order, and a first-order model with the same mean delay misplaces the velocity a
    changing tilt is still to deliver by up to T2 times the tilt's jerk.
    ``thrust_lag_s``: the vertical one's time constant (the motors, and in velocity output the
    autopilot's vertical velocity loop); ``actuation_delay_s``: the pure delay before a new
    command acts (solve and transport), not counted in the lags.
    ``velocity_window_s``: the velocity the NMPC starts from is the mean of the estimates of
    this last window (s), brought up to the newest one's time with the acceleration (the
    tilt's horizontally, the modelled thrust response vertically): for an estimate with
    white noise (the SITL's); 0 = the newest estimate alone (an EKF's output is already
    smooth).
    ``late_fraction``: a solve that takes longer than this fraction of delta (autopilot time)
    is late; the previous plan's next input is used.
    ``prepare_next_solve``: after each solve, while the loop waits for the next frame, the
    worker solves again from the state the plan predicts for the next tick
    (:meth:`companion.control.nmpc.RobustNMPC.prepare`); the next solve starts from that
    solution and needs fewer iterations between frame and setpoint (same answer).
    ``status_rate_hz``: NAMED_VALUE_FLOAT / log rate to the GCS.
    ``velocity_aid``: the autopilot's velocity error measured from the frames
    (:mod:`companion.estimation.velocity_aid`), taken off every velocity the servo uses.
    ``disturbance``: the disturbance acceleration estimated from the settled velocity and the
    inputs sent (:mod:`companion.estimation.disturbance`); the servo sends the NMPC's input
    less it (offset-free), and the NMPC's input box is shifted by it.
    ``converged_tolerance``, ``converged_velocity_m_s``: converged means every image moment
    within the first of the reference (s1..s3 in units of z*: 0.02 is 2 cm at z* = 1 m; s4 in
    rad), every velocity within the second (m/s, V) and the disturbance estimate settled, for
    ``supervisor.converged_dwell_s``.
    ``hold_safe_s``: every input sent is one the vehicle may hold this long (s) from the
    velocity it is sent at without leaving the velocity bound (an autopilot holds the last
    setpoint until the next; a starved companion sends it late); 0 = no such clip.
    ``max_state_age_s``: no new input is computed from a state older than this (s, autopilot
    time, to the tick: from the frame's capture beyond the camera's own minimum latency
    ``vision.source.capture_latency_s``, or from the velocity estimate's stamp, whichever is
    older); ``max_open_loop_s``: a plan's inputs are flown at most this long (s) past the
    measurement of the state it was solved from. A starved companion (frames or
    telemetry late, solves late) flies the plan while it is valid, then holds: a zero
    velocity the autopilot's own loop keeps (:meth:`companion.servo_tick.ServoMixin._hold`).
    """

    predict_latency: bool = True
    actuation_delay_s: float = field(default=0.0, metadata=non_negative())
    attitude_lag_s: float = field(default=0.06, metadata=non_negative())
    attitude_lag_t2_s2: float = field(default=0.0, metadata=non_negative())
    thrust_lag_s: float = field(default=0.0, metadata=non_negative())
    velocity_window_s: float = field(default=0.0, metadata=non_negative())
    late_fraction: float = field(default=0.5, metadata=non_negative())
    prepare_next_solve: bool = True
    status_rate_hz: float = field(default=2.0, metadata=non_negative())
    velocity_aid: VelocityAidConfig = field(default_factory=VelocityAidConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    converged_tolerance: float = field(default=0.02, metadata=non_negative())
    converged_velocity_m_s: float = field(default=0.05, metadata=non_negative())
    hold_safe_s: float = field(default=0.2, metadata=non_negative())
    max_state_age_s: float = field(default=0.25, metadata=positive())
    max_open_loop_s: float = field(default=0.5, metadata=positive())


@dataclass(frozen=True)
class Profile:
    path: Path
    camera: CameraModel
    target: TargetModel
    desired: DesiredConfig
    vision: VisionConfig
    control: ControlConfig
    link: LinkConfig
    supervisor: SupervisorConfig
    servo: ServoConfig


def load_profile(path: str | Path, *, read_taught: bool = True) -> Profile:
    """Load and check a companion profile; raise ProfileError naming the bad key.

    Everything a command reads later is read here, so that a bad file fails before anything
    starts: the design file (present, made for these numbers) and the taught pose
    (``desired.taught_file``; not with ``read_taught`` false, for ``companion teach``, which
    writes it)."""
    path = Path(path)
    doc = read_document(path)
    unknown = sorted(set(map(str, doc)) - set(SECTIONS) - set(FOREIGN))
    if unknown:
        raise ProfileError(unknown[0], f"unknown section (expected: {', '.join(SECTIONS)})")
    camera, target, vision, desired = load_vision_profile(path, read_taught=read_taught)
    control, _ = load_control_profile(path)
    link = load_link_config(path)
    supervisor = build(SupervisorConfig, doc.get("supervisor"), "supervisor")
    servo = build(ServoConfig, doc.get("servo"), "servo")
    _check_design_file(control, desired.height_m, path)
    return Profile(path, camera, target, desired, vision, control, link, supervisor, servo)


def _check_design_file(control: ControlConfig, z_star: float, path: Path) -> None:
    """ProfileError naming ``control.design_file`` unless it holds a design of these numbers."""
    from companion.control import design

    file = control.design_file
    redo = f"run `companion design --profile {path}`"
    if not Path(file).is_file():
        raise ProfileError("control.design_file", f"{file} does not exist ({redo})")
    try:
        d = design.load(file)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ProfileError(
            "control.design_file", f"{file} is not a design file: {exc} ({redo})"
        ) from None
    if d.fingerprint != design.fingerprint(design.design_inputs(control, z_star)):
        raise ProfileError("control.design_file", f"{file} was made for other numbers ({redo})")
