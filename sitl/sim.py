"""The SITL main loop: one tick per physics step, in simulation time, paced to ``speed``.

A tick reads top to bottom: disturbance and wind, autopilot (on the last estimate), vehicle step,
estimator (sensors plus the estimator's errors), MAVLink streams (from the estimate), camera
(from the truth), truth log, network input. Simulation time is the only clock
anything outside sees; the wall clock only paces the loop (``speed`` times real time, or as
fast as possible with ``speed = inf``).
"""

from __future__ import annotations

import logging
import math
import select
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.autopilot.personality import personality
from sitl.autopilot.quat import Quat, euler_of, yaw_of
from sitl.camera.info import camera_facts
from sitl.camera.pinhole import min_edge_px, project_points
from sitl.camera.render import CameraRenderer
from sitl.camera.stream import FrameStreamer, MpegTsStreamer
from sitl.config import ScenarioConfig, SitlConfig
from sitl.mavlink.endpoint import CameraAdvert, MavlinkEndpoint
from sitl.mavlink.params import ParamServer
from sitl.mavlink.telemetry import HomePosition
from sitl.truthlog import TruthLog
from sitl.vehicle.disturbance import make_disturbance
from sitl.vehicle.estimator import Estimator
from sitl.vehicle.quadrotor import G, Quadrotor
from sitl.vehicle.sensors import Sensors
from sitl.vehicle.trim import hover_trim
from sitl.vehicle.wind import make_wind

log = logging.getLogger("sitl")

# Falling behind the requested speed by more than this re-anchors the pacing instead of
# bursting to catch up (a burst would starve the client of wall time).
MAX_LAG_S = 0.25


@dataclass(frozen=True)
class RunOptions:
    scenario: str = "ground"
    speed: float = 1.0
    instance: int = 0
    camera: bool = True
    truth_log: Path | None = None
    truth_rate_hz: float = 50.0
    signing_key: bytes | None = None
    duration_s: float | None = None
    autopilot: str = "px4"  # personality: "px4" or "ardupilot" (sitl.autopilot.personality)
    tcp_port: int | None = None  # also serve the API link on this TCP port (+ instance)


class Simulation:
    """Builds the world from a profile and runs it; ``stop()`` ends ``run()`` after the tick."""

    def __init__(self, cfg: SitlConfig, opts: RunOptions) -> None:
        if opts.scenario not in cfg.scenarios:
            raise KeyError(
                f"no scenario '{opts.scenario}' in the profile (have: {', '.join(cfg.scenarios)})"
            )
        self.cfg = cfg
        self.opts = opts
        scenario = cfg.scenarios[opts.scenario]
        self.t = 0.0
        self.dt = 1.0 / cfg.vehicle.physics_rate_hz
        self._pending_text: list[tuple[int, str]] = []
        self.endpoint: MavlinkEndpoint | None = None

        self.vehicle = Quadrotor(
            cfg.vehicle, scenario.position_m, scenario.yaw_rad, scenario.airborne
        )
        trim = self._trim_hover(scenario) if scenario.airborne else None
        est_cfg = cfg.estimator
        self.estimator = Estimator(
            Sensors(cfg.sensor_noise),
            est_cfg.errors(opts.autopilot) if est_cfg.enabled else None,
            est_cfg.seed,
            self.dt,
        )
        self.disturbance = make_disturbance(scenario.disturbance or cfg.disturbance)
        self.air = make_wind(scenario.wind or cfg.wind)
        who = personality(opts.autopilot)
        self.params = ParamServer(who.params, who.validate, cfg.params, who.bytewise)
        self.autopilot = who.autopilot(cfg.autopilot, cfg.vehicle, self.params.values, self._emit)
        self.estimate = self.estimator.update(0.0, self.vehicle)
        if scenario.airborne and self.estimator.enabled:
            # It has been flying on its estimate: it holds where it believes it is, and puts
            # the ground below where its altitude estimate puts it.
            e = self.estimate
            ground_z = e.position_ned[2] - self.vehicle.position_ned[2]
            self.autopilot.start_airborne(0.0, e.position_ned, yaw_of(e.q), ground_z)
        elif scenario.airborne:
            self.autopilot.start_airborne(0.0, scenario.position_m, scenario.yaw_rad)
        if trim is not None:
            self.autopilot.trim_hover(*trim)
        self.home = HomePosition(
            cfg.mavlink.home_lat_deg, cfg.mavlink.home_lon_deg, cfg.mavlink.home_alt_m
        )
        self.motor_cmd = (0.0, 0.0, 0.0, 0.0)
        self.wind = (0.0, 0.0, 0.0)  # the disturbance acceleration (m/s^2, NED)
        self.wind_ned = (0.0, 0.0, 0.0)  # the air's velocity (m/s, NED)

        cam_cfg = cfg.camera
        self._target_points = np.array(cfg.target.points_m, dtype=float)
        self.renderer: CameraRenderer | None = None
        self.streamer: FrameStreamer | None = None
        self.mpegts: MpegTsStreamer | None = None
        self.frame_number = -1
        self._frame_period = 1.0 / cam_cfg.frame_rate_hz
        self._next_frame = 0.0
        advert = None
        try:
            if opts.camera:
                self.renderer = CameraRenderer(cam_cfg, cfg.target)
                self.streamer = FrameStreamer(cam_cfg, opts.instance)
                self.mpegts = MpegTsStreamer.from_config(cam_cfg, opts.instance)
                facts = camera_facts(cam_cfg, opts.instance)
                advert = CameraAdvert(
                    vendor=facts.vendor,
                    model=facts.model,
                    focal_length_mm=facts.focal_length_mm,
                    sensor_size_mm=facts.sensor_size_mm,
                    resolution=facts.resolution,
                    frame_rate_hz=facts.frame_rate_hz,
                    uri=facts.uris[0] if facts.uris else "",
                    hfov_deg=round(facts.streams[0].hfov_deg),
                )
            self.endpoint = MavlinkEndpoint(
                cfg.mavlink,
                opts.instance,
                self,
                self.params,
                advert,
                opts.signing_key,
                tcp_port=opts.tcp_port,
            )
            self.truth = TruthLog(opts.truth_log, opts.truth_rate_hz) if opts.truth_log else None
        except Exception:
            self.close()
            raise
        for severity, text in self._pending_text:
            self.endpoint.statustext(severity, text)
        self._pending_text.clear()
        self._stop = False
        self.ticks = 0
        self.wall_elapsed = 0.0

    def _trim_hover(
        self, scenario: ScenarioConfig
    ) -> tuple[Quat, tuple[float, float, float]] | None:
        """An airborne start in a steady push (the steady wind's drag, a constant disturbance)
        hovers trimmed against it, as a vehicle that has been flying in it does: the vehicle
        tilted, its rotors at the thrust that cancels the push. Returns (attitude, push m/s^2
        NED) for the autopilot's setpoints and integrator, or None when nothing pushes."""
        wind = scenario.wind or self.cfg.wind
        dist = scenario.disturbance or self.cfg.disturbance
        extra = dist.constant_m_s2 if dist.type == "constant" else (0.0, 0.0, 0.0)
        q, push = hover_trim(self.vehicle, scenario.yaw_rad, wind.steady_m_s, extra)
        if not any(push):
            return None
        f = self.cfg.vehicle.mass_kg * math.sqrt(push[0] ** 2 + push[1] ** 2 + (G + push[2]) ** 2)
        v = self.vehicle
        v.set_state(v.position_ned, (0.0, 0.0, 0.0), q, (0.0, 0.0, 0.0), (f / 4,) * 4)
        return q, push

    def _emit(self, severity: int, text: str) -> None:
        if self.endpoint is None:
            self._pending_text.append((severity, text))
        else:
            self.endpoint.statustext(severity, text)

    def stop(self) -> None:
        self._stop = True

    def step(self) -> None:
        """Advance one physics step (1 / physics_rate_hz s)."""
        self.ticks += 1
        t = self.t + self.dt
        # The autopilot keeps its own loop rates (control_rate_hz etc.); it is cheap between them.
        self.motor_cmd = self.autopilot.update(self.t, self.estimate)
        self.wind = self.disturbance.accel_ned(self.t)
        v = self.vehicle
        self.wind_ned = self.air.update(self.t, v.position_ned, v.velocity_ned)
        v.step(self.dt, self.motor_cmd, self.wind, self.wind_ned)
        self.t = t
        self.estimate = self.estimator.update(t, self.vehicle)
        assert self.endpoint is not None
        self.endpoint.publish(t)
        if self.renderer is not None and t + 1e-9 >= self._next_frame:
            self._capture(t)
        if self.streamer is not None:
            self.streamer.poll(t)
        if self.truth is not None and self.truth.due(t):
            self._log_truth(t)

    def _capture(self, t: float) -> None:
        assert self.renderer is not None and self.streamer is not None
        self._next_frame += self._frame_period
        frame = self.renderer.render(t, self.vehicle.position_ned, self.vehicle.quaternion)
        self.frame_number += 1
        self.streamer.submit(t, frame)
        if self.mpegts is not None:
            self.mpegts.write(frame.image)

    def target_hidden(self, t: float) -> bool:
        """Whether the camera sees no target now (the profile's window or a runtime hide)."""
        if self.renderer is not None:
            return self.renderer.is_hidden(t)
        tc = self.cfg.target
        return (
            tc.hidden_from_s is not None
            and tc.hidden_from_s <= t < tc.hidden_from_s + tc.hidden_for_s
        )

    def _log_truth(self, t: float) -> None:
        assert self.truth is not None
        v = self.vehicle
        px, depth = project_points(
            self._target_points, v.position_ned, v.quaternion, self.cfg.camera
        )
        min_edge = min_edge_px(px, depth, self.cfg.camera)
        ap = self.autopilot
        e = self.estimate
        att, att_est = euler_of(v.quaternion), euler_of(e.q)
        self.truth.write(
            t,
            (
                t,
                *v.position_ned,
                *v.velocity_ned,
                *v.quaternion,
                *att,
                *v.rates_frd,
                *self.wind,
                int(ap.armed),
                ap.custom_mode,
                ap.landed_state,
                int(self.target_hidden(t)),
                int(min_edge >= 0),
                min_edge,
                self.frame_number,
                *(a - b for a, b in zip(e.position_ned, v.position_ned, strict=True)),
                *(a - b for a, b in zip(e.velocity_ned, v.velocity_ned, strict=True)),
                *(math.remainder(a - b, math.tau) for a, b in zip(att_est, att, strict=True)),
                *self.wind_ned,
                *v.drag_accel_ned(self.wind_ned),
            ),
        )

    def run(self) -> None:
        """Tick until ``stop()`` or the duration; pace to ``speed`` x real time."""
        assert self.endpoint is not None
        speed = self.opts.speed
        paced = math.isfinite(speed) and speed > 0
        # The sockets are asked for before every select(): a TCP client's may have closed.
        fds = self.endpoint.filenos
        start = wall0 = time.perf_counter()
        sim0 = self.t
        lag_warned = False
        end = self.opts.duration_s
        while not self._stop and (end is None or self.t < end - 1e-9):
            self.step()
            if paced:
                target = wall0 + (self.t - sim0) / speed
                now = time.perf_counter()
                if now - target > MAX_LAG_S:
                    if not lag_warned:
                        log.warning(
                            "cannot keep %.0fx real time; running as fast as possible", speed
                        )
                        lag_warned = True
                    wall0, sim0 = now, self.t
                while (remaining := target - time.perf_counter()) > 0:
                    ready, _, _ = select.select(fds(), [], [], remaining)
                    if not ready:
                        break
                    self.endpoint.poll(self.t)
            # One select() per tick is cheaper than a failing recvfrom() per socket.
            if select.select(fds(), [], [], 0)[0]:
                self.endpoint.poll(self.t)
        self.wall_elapsed = time.perf_counter() - start

    def close(self) -> None:
        for part in (self.streamer, self.mpegts, self.endpoint, getattr(self, "truth", None)):
            if part is not None:
                part.close()
