"""Step-response fits of the inner loops: pure delay and first-order lag (pure functions).

A first-order-plus-dead-time (FOPDT) response to a command step of size A at ``t_s``:

    y(t) = y0 + A (1 - exp(-t' / tau)),   t' = max(t - t_s - d, 0)

with ``d`` the pure delay and ``tau`` the time constant. Its *mean delay* d + tau is the first
moment of the impulse response: the area between the command step and the (normalised)
response, which is what a first-order lag of that time constant also has.

Two kinds of step are fitted:
- ``level``: a measured angle (rad) following a commanded tilt step (roll, pitch);
- ``ramp``: a measured velocity (m/s, NED z) whose acceleration follows a thrust step as
  above, on top of a slowly changing one (a hover thrust not exactly right, a0; the drag of
  the velocity the step gains, as a constant jerk 2 j):

      v(t) = v0 + a0 (t - t_s) + j (t - t_s)^2 + A (t' - tau (1 - exp(-t' / tau)))

The mean delay of a ``level`` step is measured as that area itself, from the samples
(:func:`_area_moments`): the attitude loop's response is S-shaped, not FOPDT, and on the SITL a
FOPDT fit gives a d + tau 7 ms longer than the area. The same samples give the second moment
M2 = integral of t (1 - y(t)) dt, so that the response is also matched by
``1 / (1 + T1 s + T2 s^2)`` with T1 the mean delay and T2 = T1^2 - M2 (the servo's
``attitude_lag_t2_s2``; a first-order lag has T2 = 0). For a ``ramp`` it is d + tau, which there
is the velocity's settled offset behind an instant response: that offset is A times the area
whatever the shape.

Both are fitted by variable projection: for each (d, tau) the coefficients that enter
linearly (y0, A; or v0, a0, j, A) are the least-squares solution, so only (d, tau) is searched
(a coarse grid, then a bounded local refinement). Times are seconds (autopilot clock).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import least_squares

from companion.lag_plan import StepSpec

StepKind = Literal["level", "ramp"]

MIN_BEFORE = 3  # samples before the step: the baseline (and a0) must be seen
MIN_AFTER = 8  # samples after it
TAU_MIN_S = 0.002
# A fit whose gain is outside this band of the commanded step did not see that step (nothing
# moved, the wrong axis moved, or something else moved the vehicle): flagged, not used.
GAIN_BAND = {"level": (0.5, 1.5), "ramp": (0.3, 3.0)}
# A level step's area is integrated over this many FOPDT mean delays (at least MIN_SETTLE_S):
# a FOPDT response is then within e^-4 of its final value, the attitude loop's within 0.5 %.
SETTLE_MEAN_DELAYS = 5.0
MIN_SETTLE_S = 0.3
MIN_TAIL = 5  # samples of the final value; else the window's last TAIL_FRACTION
TAIL_FRACTION = 0.4
MAX_REL_RMS = 0.25  # residual RMS above this fraction of the fitted step: not a FOPDT step


@dataclass(frozen=True)
class StepFit:
    """One fitted step. ``amplitude``: the commanded step (rad for tilts; m/s^2 NED z the
    thrust step should give for ``ramp``); ``gain``: fitted step / amplitude; ``delay_s``,
    ``tau_s``: the FOPDT fit (s); ``mean_delay_s``: the mean delay (s; see the module
    docstring); ``t2_s2``: T2 of the second-order match (s^2; level steps, else NaN);
    ``rms``: the fit's residual RMS in the measured quantity's unit (rad, or m/s); ``ok``
    False with ``reason`` when the step is not used."""

    axis: str
    amplitude: float
    t_step_s: float
    delay_s: float
    tau_s: float
    mean_delay_s: float
    gain: float
    rms: float
    samples: int
    ok: bool
    reason: str = ""
    t2_s2: float = math.nan


def _basis(t: np.ndarray, d: float, tau: float, kind: StepKind) -> np.ndarray:
    """Columns multiplying (y0, A) for ``level`` or (v0, a0, j, A) for ``ramp``; ``t`` from
    the step (s)."""
    tp = np.maximum(t - d, 0.0)
    decay = -np.expm1(-tp / tau)  # 1 - exp(-t'/tau), exact for small t'
    ones = np.ones_like(t)
    if kind == "level":
        return np.column_stack([ones, decay])
    return np.column_stack([ones, t, t * t, tp - tau * decay])


def _residual(
    t: np.ndarray, y: np.ndarray, d: float, tau: float, kind: StepKind
) -> tuple[np.ndarray, np.ndarray]:
    """(residual, linear coefficients) of the best fit at this (d, tau)."""
    basis = _basis(t, d, tau, kind)
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return y - basis @ coef, coef


def fit_step(
    t_s: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    t_step_s: float,
    amplitude: float,
    kind: StepKind = "level",
    axis: str = "",
    max_delay_s: float = 0.3,
    max_tau_s: float = 0.5,
) -> StepFit:
    """Fit a FOPDT step to samples ``y`` at times ``t_s`` (s) around a command step of size
    ``amplitude`` at ``t_step_s`` (see the module docstring for the two ``kind``\\ s).

    Only the samples given are used: the caller cuts the window (some settled samples before
    the step, none after the next command change). ``max_delay_s``/``max_tau_s`` bound the
    search; a fit that ends on a bound, with a gain outside :data:`GAIN_BAND` or a residual
    over :data:`MAX_REL_RMS` of the step is returned with ``ok`` False and the reason.
    """
    t = np.asarray(t_s, dtype=float) - float(t_step_s)
    v = np.asarray(y, dtype=float)
    if t.shape != v.shape or t.ndim != 1:
        raise ValueError("t_s and y must be 1-D and of the same length")
    if amplitude == 0.0 or not math.isfinite(amplitude):
        raise ValueError("the commanded step must be finite and non-zero")
    before, after = int(np.sum(t <= 0.0)), int(np.sum(t > 0.0))
    if before < MIN_BEFORE or after < MIN_AFTER:
        why = f"too few samples ({before} before, {after} after the step)"
        return StepFit(axis, amplitude, t_step_s, math.nan, math.nan, math.nan, math.nan,
                       math.nan, t.size, False, why)  # fmt: skip
    max_delay_s = min(max_delay_s, 0.5 * float(t.max()))
    d, tau = _minimise(lambda d, tau: _residual(t, v, d, tau, kind)[0], max_delay_s, max_tau_s)
    res, coef = _residual(t, v, d, tau, kind)
    step = float(coef[-1])
    gain = step / amplitude
    rms = float(np.sqrt(np.mean(res**2)))
    settle = max(SETTLE_MEAN_DELAYS * (d + tau), MIN_SETTLE_S)
    if kind == "ramp":
        mean, t2 = d + tau, math.nan
    else:
        mean, m2 = _area_moments(t, v, settle)
        t2 = mean * mean - m2
    fit = StepFit(axis, amplitude, t_step_s, d, tau, mean, gain, rms, t.size, True, t2_s2=t2)
    reason = _rejection(fit, step, kind, float(t.max()), max_delay_s, max_tau_s)
    if reason:
        return dataclasses.replace(fit, ok=False, reason=reason)
    return fit


def _minimise(
    residual: Callable[[float, float], np.ndarray], max_d: float, max_tau: float
) -> tuple[float, float]:
    """(d, tau) minimising |residual(d, tau)|^2 over [0, max_d] x [TAU_MIN_S, max_tau]: a
    coarse grid (the cost has flat valleys along d + tau = const), then a bounded local
    refinement. ``max_d`` = 0 fixes d at 0."""
    grid_d = np.linspace(0.0, max_d, 31) if max_d > 0 else np.zeros(1)
    grid_tau = np.geomspace(TAU_MIN_S * 2, max_tau, 24)
    _, d0, tau0 = min(
        (float(np.sum(residual(d, tau) ** 2)), d, tau) for d in grid_d for tau in grid_tau
    )
    if max_d <= 0:
        sol = least_squares(
            lambda p: residual(0.0, p[0]), [tau0], bounds=([TAU_MIN_S], [max_tau]), x_scale=[0.01]
        )
        return 0.0, float(sol.x[0])
    lo, hi = np.array([0.0, TAU_MIN_S]), np.array([max_d, max_tau])
    x0 = np.clip([d0, tau0], lo + 1e-6, hi - 1e-6)
    sol = least_squares(lambda p: residual(p[0], p[1]), x0, bounds=(lo, hi), x_scale=[0.01, 0.01])
    return float(sol.x[0]), float(sol.x[1])


@dataclass(frozen=True)
class PureDelay:
    """The pure delay of the thrust steps fitted together (one ``delay_s`` and ``tau_s`` for
    all, each its own baseline and step). ``resolved``: the data show it, i.e. the fit with
    it beats the fit with d = 0 by more than chance (a likelihood-ratio ``statistic`` over
    LR_THRESHOLD); at 50 Hz and 1 cm/s of velocity noise a 20 ms lag's start is two samples,
    and delay and time constant trade along d + tau = const."""

    delay_s: float
    tau_s: float
    statistic: float
    resolved: bool


LR_THRESHOLD = 3.84  # chi-square, one degree of freedom, 95 %
UNRESOLVED_NOTE_S = 0.002  # an unresolved best fit this small is no news: no warning


def shared_pure_delay(
    windows: Sequence[tuple[np.ndarray, np.ndarray]], max_delay_s: float = 0.1
) -> PureDelay:
    """:class:`PureDelay` of ``ramp`` windows (t from each step (s), velocity m/s)."""
    if not windows:
        raise ValueError("no thrust step to fit")

    def residual(d: float, tau: float) -> np.ndarray:
        return np.concatenate([_residual(t, y, d, tau, "ramp")[0] for t, y in windows])

    max_d = min(max_delay_s, *(0.5 * float(t.max()) for t, _ in windows))
    d, tau = _minimise(residual, max_d, 0.5)
    _, tau0 = _minimise(residual, 0.0, 0.5)
    sse, sse0 = float(np.sum(residual(d, tau) ** 2)), float(np.sum(residual(0.0, tau0) ** 2))
    dof = sum(t.size for t, _ in windows) - 2 - 4 * len(windows)
    stat = (sse0 - sse) / (sse / dof) if sse > 0 and dof > 0 else math.inf
    return PureDelay(d, tau, stat, stat > LR_THRESHOLD)


def _area_moments(t: np.ndarray, y: np.ndarray, settle_s: float) -> tuple[float, float]:
    """Area (s) between the unit step at t = 0 and the normalised response, and its first
    moment, the integral of t (1 - y) (s^2), by trapezoids over the samples up to
    ``settle_s`` (the response at t = 0 interpolated).

    Baseline and final value are the means before the step and after ``settle_s``: the fit's
    own y0 and A are bent by the shape it cannot follow (0.3 % of the step over 1 s is 3 ms).
    The area stops at ``settle_s`` because the final value's noise weighs in proportion to the
    time integrated."""
    after = t > 0.0
    tail = t >= settle_s
    if np.sum(tail) < MIN_TAIL:
        tail = t >= (1.0 - TAIL_FRACTION) * float(t.max())
        settle_s = float(t.max())
    y0 = float(np.mean(y[~after]))
    step = float(np.mean(y[tail])) - y0
    k = int(np.argmax(after))
    y_at_0 = np.interp(0.0, t[k - 1 : k + 1], y[k - 1 : k + 1])
    inside = after & (t <= settle_s)
    tt = np.concatenate([[0.0], t[inside]])
    gap = 1.0 - (np.concatenate([[y_at_0], y[inside]]) - y0) / step
    return float(np.trapezoid(gap, tt)), float(np.trapezoid(tt * gap, tt))


def _rejection(
    fit: StepFit, step: float, kind: StepKind, span_s: float, max_d: float, max_tau: float
) -> str:
    lo, hi = GAIN_BAND[kind]
    if not lo <= fit.gain <= hi:
        what = "no response" if abs(fit.gain) < lo else "response"
        return f"{what}: {fit.gain:.0%} of the commanded step (want {lo:.0%}..{hi:.0%})"
    # The yardstick is what the step moved: the angle, or the velocity it gained by the end.
    moved = abs(step) if kind == "level" else abs(step) * span_s
    if fit.rms > MAX_REL_RMS * moved:
        return f"poor fit: residual {fit.rms:.2g} against a change of {moved:.2g}"
    if fit.delay_s >= max_d * 0.999 or fit.tau_s >= max_tau * 0.999:
        return "fit ended on its bound (delay or time constant too long for the window)"
    return ""


@dataclass(frozen=True)
class StepFits:
    """Every fitted step, and the thrust steps' shared pure delay (None: no usable one)."""

    tilt: list[StepFit]
    thrust: list[StepFit]
    pure_delay: PureDelay | None


def fit_steps(
    specs: Sequence[StepSpec],
    attitude: Sequence[tuple[int, float, float]],
    velocity: Sequence[tuple[int, tuple[float, float, float]]],
) -> StepFits:
    """The fits of the steps ``specs`` (:func:`companion.lag_plan.step_specs`) from the
    recorded ``attitude`` (t us, roll, pitch rad) and ``velocity`` (t us, v NED m/s): roll and
    pitch steps on the measured angle, thrust steps on the NED z velocity, and the thrust
    steps that are usable together for their pure delay."""
    att = np.array([(t, r, p) for t, r, p in attitude], dtype=float).reshape(-1, 3)
    vel = np.array([(t, v[2]) for t, v in velocity], dtype=float).reshape(-1, 2)
    tilt, thrust, windows = [], [], []
    for spec in specs:
        data = vel if spec.axis == "thrust" else att
        column = {"roll": 1, "pitch": 2, "thrust": 1}[spec.axis]
        end = math.inf if spec.t_end_us is None else spec.t_end_us
        keep = (data[:, 0] >= spec.t_step_us - spec.pre_us) & (data[:, 0] < end)
        t_s, y = data[keep, 0] / 1e6, data[keep, column]
        kind: StepKind = "ramp" if spec.axis == "thrust" else "level"
        fit = fit_step(t_s, y, spec.t_step_us / 1e6, spec.amplitude, kind, spec.axis)
        (thrust if spec.axis == "thrust" else tilt).append(fit)
        if kind == "ramp" and fit.ok:
            windows.append((t_s - spec.t_step_us / 1e6, y))
    return StepFits(tilt, thrust, shared_pure_delay(windows) if windows else None)


@dataclass(frozen=True)
class LagEstimate:
    """What the servo's profile keys get from the fits (s), and how they were formed.

    ``actuation_delay_s``: the pure delay before any command acts, from the thrust steps
    fitted together (:class:`PureDelay`): thrust reaches the motors with no loop in between,
    so their delay is the transport and the autopilot's processing, which every axis shares (a
    tilt step's FOPDT delay is larger: the attitude loop's own build-up is in it). When the
    data do not resolve it (``pure_delay_resolved`` False) it is 0, with a warning when the
    best fit was not about 0 anyway.
    ``attitude_lag_t2_s2``: T2 of the tilt's second-order match (the median over the steps,
    s^2) with the pure delay d taken out as the servo predicts over it: the response's T2 is
    T2' + d T1' + d^2 / 2 for a lag (T1', T2') behind a pure delay d.
    ``attitude_lag_s`` and ``thrust_lag_s``: the mean delays (tilt: the median over the
    steps; thrust: d + tau of the steps fitted together, which weighs 50 Hz velocity noise
    better than a median of fits of two or three samples' curvature each) minus that pure
    delay, so that lag + delay is each axis's measured mean delay and nothing is
    counted twice (the servo leads the state by the lag *and* predicts over the delay).
    """

    attitude_mean_delay_s: float
    attitude_delay_s: float
    attitude_tau_s: float
    thrust_mean_delay_s: float
    thrust_delay_s: float
    pure_delay_resolved: bool
    actuation_delay_s: float
    attitude_lag_s: float
    thrust_lag_s: float
    attitude_t2_s2: float
    attitude_lag_t2_s2: float
    fit_rms_rad: float
    thrust_fit_rms_m_s: float
    per_axis_mean_delay_s: dict[str, float]
    warnings: tuple[str, ...]


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


def _rms(fits: list[StepFit]) -> float:
    if not fits:
        return math.nan
    total = sum(f.rms**2 * f.samples for f in fits)
    return math.sqrt(total / sum(f.samples for f in fits))


def estimate_lags(fits: StepFits) -> LagEstimate:
    """Combine the usable fits (``ok``) into the profile's values (see :class:`LagEstimate`).

    Raises ValueError when no tilt or no thrust step is usable: a lag not measured is not
    replaced by a guess."""
    good_tilt = [f for f in fits.tilt if f.ok]
    good_thrust = [f for f in fits.thrust if f.ok]
    if not good_tilt:
        raise ValueError(f"none of the {len(fits.tilt)} tilt steps gave a usable response")
    if not good_thrust or fits.pure_delay is None:
        raise ValueError(f"none of the {len(fits.thrust)} thrust steps gave a usable response")
    att_mean = _median([f.mean_delay_s for f in good_tilt])
    shared = fits.pure_delay
    thr_mean = shared.delay_s + shared.tau_s
    axes = sorted({f.axis for f in good_tilt})
    per_axis = {a: _median([f.mean_delay_s for f in good_tilt if f.axis == a]) for a in axes}
    warnings = []
    if len(per_axis) == 2:
        lo, hi = sorted(per_axis.values())
        if hi > 1.3 * lo:
            both = ", ".join(f"{a} {v:.3f} s" for a, v in per_axis.items())
            warnings.append(
                f"roll and pitch differ ({both}): the servo has one attitude_lag_s; the median"
                " of all steps is used"
            )
    pure = shared.delay_s if shared.resolved else 0.0
    if not shared.resolved and shared.delay_s > UNRESOLVED_NOTE_S:
        warnings.append(
            f"the thrust steps do not resolve a pure delay from their lag (best fit"
            f" {shared.delay_s * 1e3:.0f} ms, no better than none: statistic"
            f" {shared.statistic:.1f} < {LR_THRESHOLD}): actuation_delay_s is 0 and each mean"
            " delay goes whole into its lag; add the link and solve time you know"
        )
    if pure > min(att_mean, thr_mean):
        warnings.append(
            f"the pure delay ({pure:.3f} s) exceeds a mean delay: a lag is clipped at 0"
        )
    att_t2 = _median([f.t2_s2 for f in good_tilt])
    att_lag = max(att_mean - pure, 0.0)
    rejected = [f for f in (*fits.tilt, *fits.thrust) if not f.ok]
    if rejected:
        warnings.append(f"{len(rejected)} step(s) not used (see the table)")
    return LagEstimate(
        attitude_mean_delay_s=att_mean,
        attitude_delay_s=_median([f.delay_s for f in good_tilt]),
        attitude_tau_s=_median([f.tau_s for f in good_tilt]),
        thrust_mean_delay_s=thr_mean,
        thrust_delay_s=shared.delay_s,
        pure_delay_resolved=shared.resolved,
        actuation_delay_s=pure,
        attitude_lag_s=att_lag,
        thrust_lag_s=max(thr_mean - pure, 0.0),
        attitude_t2_s2=att_t2,
        attitude_lag_t2_s2=max(att_t2 - pure * att_lag - 0.5 * pure * pure, 0.0),
        fit_rms_rad=_rms(good_tilt),
        thrust_fit_rms_m_s=_rms(good_thrust),
        per_axis_mean_delay_s=per_axis,
        warnings=tuple(warnings),
    )
