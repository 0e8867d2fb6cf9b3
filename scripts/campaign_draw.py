"""The campaign's draw: every flight's initial pose, disturbance, sensor noise, camera
latency and drops, faults and (with ``--wind``) wind, from (seed, index) alone, and the SITL
overrides that fly it."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from flightlib import PAPER_TARGET

from sitl.camera.pinhole import intrinsics, project_points, quaternion_from_euler
from sitl.config import VehicleConfig, load_sitl_config
from sitl.vehicle.quadrotor import Quadrotor
from sitl.vehicle.trim import hover_trim

FAULT_KINDS = ("target_hidden", "link_cut", "companion_killed", "gcs_takeover")
FAULT_PROBABILITY = {
    "target_hidden": 0.25,
    "link_cut": 0.25,
    "companion_killed": 0.2,
    "gcs_takeover": 0.12,
}
DISTURBANCE_TYPES = ("none", "constant", "bounded_random", "gust")
WIND_TURBULENCE = ("none", "light", "moderate")
WIND_GUST_PROBABILITY = 0.3


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind`` from FAULT_KINDS, ``after_s`` sim seconds after the
    companion (re)enters servoing, ``duration_s`` (hidden/cut time, or the restart delay)."""

    kind: str
    after_s: float
    duration_s: float


@dataclass(frozen=True)
class FlightDraw:
    """Everything one flight varies, drawn from (seed, index) alone so it can be replayed.

    ``position_m`` NED (m) of the vehicle hovering level at ``yaw_rad``; ``s0`` the true
    features there (V frame, z* = 1 m); ``disturbance`` the SITL's DisturbanceConfig mapping
    (accelerations in m/s^2 NED); ``magnitude_m_s2`` its 2-norm bound; ``above_w_bar`` marks
    flights drawn beyond the design's w_bar."""

    seed: int
    index: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    s0: tuple[float, float, float, float]
    min_edge_px: float
    disturbance: dict[str, Any]
    magnitude_m_s2: float
    above_w_bar: bool
    sensor_noise: dict[str, float]
    latency_s: float
    drop_probability: float
    faults: tuple[Fault, ...] = ()
    # The SITL's WindConfig mapping (air velocity m/s NED, turbulence, gust), or None (calm);
    # ``wind_accel_m_s2``: the steady wind's push on the hovering vehicle (m/s^2, its drag).
    wind: dict[str, Any] | None = None
    wind_accel_m_s2: float = 0.0


@dataclass(frozen=True)
class DrawLimits:
    """The region flights start in and what they may be subjected to, from the profile."""

    s_max: tuple[float, float, float, float]
    z_star_m: float
    w_bar: float
    t_abort_s: float
    offboard_loss_s: float = 1.0  # the SITL's COM_OF_LOSS_T
    edge_min_px: float = 20.0  # the NMPC's visibility margin (10 px binned) plus slack
    s_inset: float = 0.1  # start this far inside |s1|, |s2| <= 1
    height_m: tuple[float, float] = (1.5, 3.8)
    yaw_max_rad: float = 0.8
    above_fraction: float = 0.15
    above_factor: tuple[float, float] = (1.5, 4.0)
    wind: bool = False  # draw a wind for every flight too
    wind_accel_max_m_s2: float = 1.0  # the steady wind's push, up to this (m/s^2)
    # The SITL's vehicle (its mass and drag turn a push into a wind, and tilt its hover).
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)


def limits_from_profile(profile: Path, **overrides: Any) -> DrawLimits:
    """Bounds (s_max, z*, w_bar, t_abort_s) read from the companion's sections of ``profile``,
    the vehicle's mass and horizontal drag from its sitl: section."""
    doc = yaml.safe_load(profile.read_text())
    return DrawLimits(
        s_max=tuple(float(v) for v in doc["control"]["bounds"]["s_max"]),
        z_star_m=float(doc["desired"]["height_m"]),
        w_bar=float(doc["control"]["w_bar"]),
        t_abort_s=float(doc.get("supervisor", {}).get("t_abort_s", 5.0)),
        offboard_loss_s=float(doc["sitl"].get("params", {}).get("COM_OF_LOSS_T", 1.0)),
        vehicle=load_sitl_config(profile).vehicle,
        **overrides,
    )


def edge_distance_px(pixels: np.ndarray, width: int, height: int) -> float:
    """Smallest distance (binned px) of any projected point to the image border."""
    if not np.all(np.isfinite(pixels)):
        return -math.inf
    col, row = pixels[:, 0], pixels[:, 1]
    d = np.minimum.reduce([col + 0.5, width - 0.5 - col, row + 0.5, height - 0.5 - row])
    return float(d.min())


def draw_pose(
    rng: random.Random,
    lim: DrawLimits,
    camera: Any,
    wind_ned: tuple[float, float, float] | None = None,
) -> tuple[tuple[float, float, float], float, tuple[float, float, float, float], float]:
    """A hovering pose with s inside X and the whole target in the image (rejection sampling),
    the camera tilted with the vehicle's hover trim in the steady wind ``wind_ned`` (m/s, NED;
    None: calm, level).

    Returns (position NED m, yaw rad, s0 = (s1, s2, s3, s4), smallest edge distance px)."""
    centroid = np.mean(np.asarray(PAPER_TARGET, dtype=float), axis=0)
    _, _, _, width, height = intrinsics(camera)
    smax = min(lim.s_max[0], lim.s_max[1]) - lim.s_inset
    hi = min(lim.height_m[1], lim.s_max[2] * lim.z_star_m - lim.s_inset)
    yaw_max = min(lim.yaw_max_rad, lim.s_max[3])
    for _ in range(10_000):
        s1, s2 = rng.uniform(-smax, smax), rng.uniform(-smax, smax)
        h = rng.uniform(lim.height_m[0], hi)
        yaw = rng.uniform(-yaw_max, yaw_max)
        c, s = math.cos(yaw), math.sin(yaw)
        xg, yg = s1 * lim.z_star_m, s2 * lim.z_star_m
        # x_g^v = Rz(yaw)^T (c - p): so p = c - Rz(yaw) (xg, yg)
        pos = (
            float(centroid[0] - (c * xg - s * yg)),
            float(centroid[1] - (s * xg + c * yg)),
            float(centroid[2] - h),
        )
        q = quaternion_from_euler(0.0, 0.0, yaw)
        if wind_ned is not None:
            q, _ = hover_trim(Quadrotor(lim.vehicle, pos, yaw, hovering=True), yaw, wind_ned)
        pixels, _ = project_points(np.asarray(PAPER_TARGET), pos, q, camera)
        edge = edge_distance_px(pixels, width, height)
        if edge >= lim.edge_min_px:
            s0 = (s1, s2, h / lim.z_star_m, -yaw)  # s4 = psi* - psi with psi* = 0
            return pos, yaw, s0, edge
    raise RuntimeError("no initial pose satisfies the limits")


def draw_disturbance(rng: random.Random, lim: DrawLimits) -> tuple[dict[str, Any], float, bool]:
    """A SITL disturbance mapping, its 2-norm bound (m/s^2) and whether it exceeds w_bar."""
    above = rng.random() < lim.above_fraction
    kind = rng.choice(DISTURBANCE_TYPES[1:]) if above else rng.choice(DISTURBANCE_TYPES)
    if above:
        mag = lim.w_bar * rng.uniform(*lim.above_factor)
    else:
        mag = lim.w_bar * rng.uniform(0.2, 1.0)
    seed = rng.randrange(1_000_000)
    if kind == "none":
        return {"type": "none"}, 0.0, False
    if kind == "bounded_random":
        process = rng.choice(("piecewise_constant", "gauss_markov"))
        d = {"type": kind, "w_bar": round(mag, 6), "process": process, "seed": seed}
        d["hold_s" if process == "piecewise_constant" else "tau_s"] = round(rng.uniform(0.2, 2), 3)
        return d, mag, above
    direction = np.array([rng.gauss(0, 1) for _ in range(3)])
    vec = [round(float(v), 6) for v in direction / np.linalg.norm(direction) * mag]
    if kind == "constant":
        return {"type": kind, "constant_m_s2": vec, "seed": seed}, mag, above
    period = round(rng.uniform(1.0, 6.0), 3)
    return (
        {"type": kind, "gust_amplitude_m_s2": vec, "gust_period_s": period, "seed": seed},
        (mag),
        above,
    )


def wind_speed_for(accel_m_s2: float, lim: DrawLimits) -> float:
    """The horizontal air speed (m/s) whose drag pushes the hovering vehicle with
    ``accel_m_s2``: m a = k w + rho CdA w^2 / 2 (the SITL's drag model, docs/sitl-wind.md)."""
    v = lim.vehicle
    a2 = 0.5 * v.air_density_kg_m3 * v.drag_cd_area_m2[0]
    k, f = v.linear_drag_n_s_m[0], v.mass_kg * accel_m_s2
    return (-k + math.sqrt(k * k + 4.0 * a2 * f)) / (2.0 * a2) if a2 > 0 else f / k


def draw_wind(seed: int, index: int, lim: DrawLimits) -> tuple[dict[str, Any], float]:
    """Flight ``index``'s wind (the SITL's WindConfig mapping) and its steady push (m/s^2).

    A steady horizontal wind pushing up to ``wind_accel_max_m_s2``, from any direction; Dryden
    turbulence none, light or moderate; with WIND_GUST_PROBABILITY a 1-cosine gust of 0.2-0.5
    m/s^2 more push, 1-3 s long, 3-15 s into the flight. Its own random stream: the wind does
    not depend on the rest of the draw (whose pose keeps the target in view of the camera
    tilted into it, so may differ from the calm campaign's)."""
    rng = random.Random(f"campaign:{seed}:{index}:wind")
    accel = rng.uniform(0.0, lim.wind_accel_max_m_s2)
    heading = rng.uniform(-math.pi, math.pi)
    speed = wind_speed_for(accel, lim)
    wind: dict[str, Any] = {
        "steady_m_s": [
            round(speed * math.cos(heading), 4),
            round(speed * math.sin(heading), 4),
            0.0,
        ],
        "turbulence": rng.choice(WIND_TURBULENCE),
        "seed": rng.randrange(1_000_000),
    }
    if rng.random() < WIND_GUST_PROBABILITY:
        gust = wind_speed_for(accel + rng.uniform(0.2, 0.5), lim) - speed
        towards = heading + rng.uniform(-0.5, 0.5)
        wind.update(
            gust_amplitude_m_s=[
                round(gust * math.cos(towards), 4),
                round(gust * math.sin(towards), 4),
                0.0,
            ],
            gust_start_s=round(rng.uniform(3.0, 15.0), 3),
            gust_duration_s=round(rng.uniform(1.0, 3.0), 3),
        )
    return wind, round(accel, 4)


def draw_faults(rng: random.Random) -> tuple[Fault, ...]:
    """Each fault with its probability, in a fixed order (a GCS takeover always last)."""
    faults = []
    for kind in FAULT_KINDS:
        if rng.random() < FAULT_PROBABILITY[kind]:
            after = round(rng.uniform(0.5, 2.0), 3)
            dur = round(rng.uniform(1.0, 3.0), 3) if kind != "gcs_takeover" else 0.0
            if kind == "companion_killed":
                dur = round(rng.uniform(1.5, 3.0), 3)  # restart delay: past COM_OF_LOSS_T
            faults.append(Fault(kind, after, dur))
    return tuple(faults)


def draw_flight(seed: int, index: int, lim: DrawLimits, camera: Any) -> FlightDraw:
    """Flight ``index`` of the campaign with ``seed``: independent of every other index."""
    rng = random.Random(f"campaign:{seed}:{index}")
    wind, wind_accel = draw_wind(seed, index, lim) if lim.wind else (None, 0.0)
    steady = None if wind is None else tuple(wind["steady_m_s"])
    pos, yaw, s0, edge = draw_pose(rng, lim, camera, steady)
    dist, mag, above = draw_disturbance(rng, lim)
    noise = {
        "velocity_m_s": round(rng.uniform(0.0, 0.02), 5),
        "position_m": round(rng.uniform(0.0, 0.01), 5),
        "attitude_rad": round(rng.uniform(0.0, 0.002), 6),
        "rate_rad_s": round(rng.uniform(0.0, 0.005), 6),
        "seed": rng.randrange(1_000_000),
    }
    return FlightDraw(
        seed=seed,
        index=index,
        position_m=tuple(round(v, 5) for v in pos),
        yaw_rad=round(yaw, 5),
        s0=tuple(round(v, 5) for v in s0),
        min_edge_px=round(edge, 2),
        disturbance=dist,
        magnitude_m_s2=round(mag, 6),
        above_w_bar=above,
        sensor_noise=noise,
        latency_s=round(rng.uniform(0.0, 0.08), 4),
        drop_probability=round(rng.uniform(0.0, 0.3), 4),
        faults=draw_faults(rng),
        wind=wind,
        wind_accel_m_s2=wind_accel,
    )


def sitl_args(draw: FlightDraw) -> tuple[str, ...]:
    """The SITL's ``--set`` overrides that realise ``draw`` on the paper scenario."""
    sets = {
        "scenarios.paper.position_m": list(draw.position_m),
        "scenarios.paper.yaw_rad": draw.yaw_rad,
        "scenarios.paper.disturbance": draw.disturbance,
        "sensor_noise": draw.sensor_noise,
        "camera.latency_s": draw.latency_s,
        "camera.drop_probability": draw.drop_probability,
        "camera.seed": draw.seed * 1000 + draw.index,
    }
    if draw.wind is not None:
        sets["scenarios.paper.wind"] = draw.wind
    args: list[str] = []
    for key, value in sets.items():
        # YAML, not JSON: YAML 1.1 reads "6e-05" (no dot) as a string, PyYAML writes 6.0e-05
        text = yaml.safe_dump(value, default_flow_style=True, width=10_000)
        args += ["--set", f"{key}={text.removesuffix(chr(10)).removesuffix('...').strip()}"]
    return tuple(args)


def replay_command(draw: FlightDraw, out: Path) -> str:
    """The command that flies ``draw`` again alone (with ``--wind`` when it had a wind)."""
    return (
        f"PYTHONPATH=. .venv/bin/python scripts/campaign.py --seed {draw.seed} "
        f"--only {draw.index}{' --wind' if draw.wind is not None else ''} "
        f"--out {out / f'replay{draw.index:04d}'}"
    )
