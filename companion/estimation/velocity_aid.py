"""The autopilot's velocity error, measured by the camera.

An autopilot's velocity estimate is not the truth: PX4's EKF2 on its SIH simulator was off by
0.1-0.3 m/s (standard deviation) for seconds at a time in flight, up to 0.95 m/s after
manoeuvres, with the position it reports still near the truth; held at a zero velocity
setpoint its vehicle drifted 1-2 m in 10 s. The image moments measure the vehicle's motion
relative to the (static) target directly: between two frames the target's offset in the
virtual camera, rotated to NED with the autopilot's yaw, moves by exactly the vehicle's
displacement, to a millimetre at 1-4 m with sub-pixel centroids. The same displacement
integrated from the autopilot's velocity estimate over the same window differs by the
window's mean velocity error. Its low pass is the bias this module reports; the servo
subtracts it from every velocity it takes from the autopilot (the NMPC's state, the
displacement that brings a frame's features to now), so the state the NMPC starts from is
the image's, at the autopilot's rate. Velocity setpoints stay relative to the autopilot's own
estimate (that is what its loop closes on), so they move the true velocity by what the NMPC
asked.

Frames: NED as the autopilot's local frame has it (its yaw rotates V to NED); velocities in
m/s, times in us of the autopilot's clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.schema import non_negative, positive
from companion.servo import displacement_ned

# Frames further apart than this many windows are not compared (the autopilot's velocity
# samples cover about 5 s; a target lost and found again starts a new pair).
MAX_GAP_WINDOWS = 3


@dataclass(frozen=True)
class VelocityAidConfig:
    """Profile section ``servo.velocity_aid``.

    ``enabled``: subtract the measured velocity error; ``window_s``: the frames compared are
    this far apart (s, autopilot time; shorter follows faster, longer averages the image's
    noise: 0.3 s gives about 5 mm/s at 3 m height); ``tau_s``: the time constant of the
    error's low pass (s; PX4's errors stayed correlated for 1.5-4 s). Slow on purpose: an
    EKF's error follows the vehicle's accelerations, and an estimate that chases it feeds it
    back into the loop. Paper flights in the SITL with PX4-like errors, 3 per setting
    (window 0.5 s but the first): attitude output, tau 0.2 s (window 0.3 s) 1 of 3 crossed 0.5
    m/s by 0.63 at the input bounds; 0.8 s and 1.5 s none (margins +0.024-0.038 m/s); velocity
    output, 0.8 s 3 of 3 crossed by 0.06-0.12, 1.5 s none (+0.023-0.039, 0.006-0.019 m off),
    3 s none (+0.042-0.046, but 0.02-0.037 m off). Without the aid 3 of 3 lost the target.
    ``max_error_m_s``: a
    measured error beyond this (m/s, any axis) is a mismatched frame (a wrong detection, a
    target that moved), not the autopilot's, and restarts the estimate.
    """

    enabled: bool = True
    window_s: float = field(default=0.5, metadata=positive())
    tau_s: float = field(default=1.5, metadata=non_negative())
    max_error_m_s: float = field(default=1.5, metadata=positive())


def target_offset_ned(s: np.ndarray, yaw: float, z_star: float) -> np.ndarray:
    """(3,) m: the target's centroid from the vehicle, NED, from the moments ``s`` (4,) in V
    seen at yaw ``yaw`` (rad): s1, s2 = x_g^v / z*, y_g^v / z*, s3 = height / z*."""
    c, sn = math.cos(yaw), math.sin(yaw)
    x, y = float(s[0]) * z_star, float(s[1]) * z_star
    return np.array([c * x - sn * y, sn * x + c * y, float(s[2]) * z_star])


class VelocityAid:
    """The low-passed error of the autopilot's velocity estimate (m/s, NED), from frames."""

    def __init__(self, cfg: VelocityAidConfig, z_star: float) -> None:
        self.cfg = cfg
        self.z_star = z_star
        self._frames: deque[tuple[int, np.ndarray]] = deque()
        self.reset()

    def reset(self) -> None:
        """Forget the frames and the error (the target lost, a new engagement)."""
        self._frames.clear()
        self._error = np.zeros(3)
        self._t_us: int | None = None
        self.valid = False
        self.measured: np.ndarray | None = None  # the last window's error, before the low pass

    @property
    def error(self) -> np.ndarray:
        """(3,) m/s, NED: what the autopilot's velocity estimate has on top of the truth
        (zero until measured, or when disabled)."""
        return self._error if self.cfg.enabled else np.zeros(3)

    def update(
        self,
        t_us: int,
        s: np.ndarray,
        yaw: float,
        velocity_samples: Sequence[tuple[int, tuple[float, float, float]]],
    ) -> None:
        """A valid frame captured at ``t_us`` with moments ``s`` (4,), the vehicle at yaw
        ``yaw`` (rad, the autopilot's) then; ``velocity_samples`` the autopilot's estimates
        (time us, v NED m/s), oldest first, covering the window."""
        if self._frames and t_us <= self._frames[-1][0]:
            return
        r = target_offset_ned(s, yaw, self.z_star)
        window_us = self.cfg.window_s * 1e6
        if self._frames and t_us - self._frames[-1][0] > MAX_GAP_WINDOWS * window_us:
            self._frames.clear()  # frames came back after a gap: pair only across a window
        self._frames.append((t_us, r))
        # Keep the newest frame at least a window old: the one the next frame pairs with.
        while len(self._frames) > 2 and t_us - self._frames[1][0] >= window_us:
            self._frames.popleft()
        t0, r0 = self._frames[0]
        if t_us - t0 < 0.5 * window_us:
            return
        span_s = (t_us - t0) / 1e6
        # The target is static: the vehicle moved by the change of its offset, reversed.
        moved = r0 - r
        flown = displacement_ned(velocity_samples, t0, t_us)
        measured = (flown - moved) / span_s
        if not np.all(np.abs(measured) <= self.cfg.max_error_m_s):
            self.reset()
            return
        self.measured = measured
        if self._t_us is None or not self.valid:
            self._error = measured
        else:
            dt_s = (t_us - self._t_us) / 1e6
            a = 1.0 if self.cfg.tau_s <= 0 else 1.0 - math.exp(-dt_s / self.cfg.tau_s)
            self._error = self._error + a * (measured - self._error)
        self._t_us = t_us
        self.valid = True
