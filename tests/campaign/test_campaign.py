"""The reliability campaign: its draw (pure, replayable, inside X, target in view) and a small
campaign of real SITL + companion flights that must show no bound crossing within w_bar and no
hang (issue 7, item 5)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from campaign_draw import (
    FAULT_KINDS,
    draw_flight,
    limits_from_profile,
    replay_command,
    sitl_args,
)
from flightlib import PROFILE, ROOT

from sitl.camera.pinhole import inside_image, project_points, quaternion_from_euler
from sitl.cli import load_config
from sitl.vehicle.quadrotor import Quadrotor
from sitl.vehicle.trim import hover_trim

CI_SEED = 2  # its 8 flights inject every fault kind and fly 2 above w_bar (checked below)
CI_FLIGHTS = 8


@pytest.fixture(scope="module")
def lim():
    return limits_from_profile(PROFILE)


@pytest.fixture(scope="module")
def camera():
    return load_config(PROFILE, []).camera


def test_a_flight_is_drawn_from_seed_and_index_alone(lim, camera):
    a = draw_flight(5, 3, lim, camera)
    assert a == draw_flight(5, 3, lim, camera)  # replay with --only 3 gets the same flight
    assert a != draw_flight(5, 4, lim, camera)
    assert a != draw_flight(6, 3, lim, camera)


def test_initial_poses_are_inside_x_and_see_the_whole_target(lim, camera):
    target = np.asarray(load_config(PROFILE, []).target.points_m)
    for i in range(60):
        d = draw_flight(11, i, lim, camera)
        x, y, z = d.position_m
        # s from the pose, independently of the draw's own s0
        c, s = math.cos(d.yaw_rad), math.sin(d.yaw_rad)
        centroid = target.mean(axis=0)
        s1 = (c * (centroid[0] - x) + s * (centroid[1] - y)) / lim.z_star_m
        s2 = (-s * (centroid[0] - x) + c * (centroid[1] - y)) / lim.z_star_m
        s3 = (centroid[2] - z) / lim.z_star_m
        assert abs(s1) <= lim.s_max[0] and abs(s2) <= lim.s_max[1]
        assert 0 < s3 <= lim.s_max[2]
        assert np.allclose((s1, s2, s3), d.s0[:3], atol=1e-3)
        pixels, depth = project_points(
            target, d.position_m, quaternion_from_euler(0, 0, d.yaw_rad), camera
        )
        assert inside_image(pixels, depth, camera).all()
        assert 0.0 <= d.latency_s <= 0.08 and 0.0 <= d.drop_probability <= 0.3
        if d.above_w_bar:
            assert d.magnitude_m_s2 > lim.w_bar
        else:
            assert d.magnitude_m_s2 <= lim.w_bar


def test_the_draw_is_accepted_by_the_sitl_profile(lim, camera):
    for i in range(12):
        d = draw_flight(CI_SEED, i, lim, camera)
        args = sitl_args(d)
        cfg = load_config(PROFILE, [a for a in args if a != "--set"])
        paper = cfg.scenarios["paper"]
        assert np.allclose(paper.position_m, d.position_m)
        assert paper.disturbance.type == d.disturbance["type"]
        assert math.isclose(cfg.camera.latency_s, d.latency_s)


def test_a_wind_draw_pushes_as_drawn_and_the_tilted_camera_sees_the_target(lim, camera):
    """``--wind`` adds a wind to each flight; its steady part pushes the hovering SITL vehicle,
    through the SITL's own drag, with the drawn acceleration; the camera, tilted with the
    vehicle's hover trim into it, sees the whole target; the SITL takes the wind."""
    windy = dataclasses.replace(lim, wind=True)
    vehicle = load_config(PROFILE, []).vehicle
    target = np.asarray(load_config(PROFILE, []).target.points_m)
    turbulence, gusts = set(), 0
    for i in range(40):
        assert draw_flight(7, i, lim, camera).wind is None
        d = draw_flight(7, i, windy, camera)
        assert d.wind is not None and 0.0 <= d.wind_accel_m_s2 <= lim.wind_accel_max_m_s2
        steady = tuple(d.wind["steady_m_s"])
        quad = Quadrotor(vehicle, d.position_m, d.yaw_rad, hovering=True)
        push = np.linalg.norm(quad.drag_accel_ned(steady))
        assert push == pytest.approx(d.wind_accel_m_s2, abs=2e-3)
        q, _ = hover_trim(quad, d.yaw_rad, steady)
        pixels, depth = project_points(target, d.position_m, q, camera)
        assert inside_image(pixels, depth, camera).all()
        cfg = load_config(PROFILE, [a for a in sitl_args(d) if a != "--set"])
        wind = cfg.scenarios["paper"].wind
        assert wind is not None and np.allclose(wind.steady_m_s, d.wind["steady_m_s"])
        turbulence.add(wind.turbulence)
        gusts += wind.gust_start_s is not None
    assert turbulence == {"none", "light", "moderate"} and 0 < gusts < 40
    # the replay command draws the same flight, wind included
    assert " --wind " in replay_command(d, Path("out"))
    assert "--wind" not in replay_command(draw_flight(7, 0, lim, camera), Path("out"))


def test_the_ci_draw_covers_every_fault_and_some_flights_above_w_bar(lim, camera):
    draws = [draw_flight(CI_SEED, i, lim, camera) for i in range(CI_FLIGHTS)]
    kinds = {f.kind for d in draws for f in d.faults}
    assert kinds == set(FAULT_KINDS)
    assert any(d.above_w_bar for d in draws) and not all(d.above_w_bar for d in draws)


@pytest.fixture(scope="module")
def ci_campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict, Path]:
    """One small campaign (8 flights, one at a time, fixed seed) shared by the checks below.
    One at a time: two SITLs and two companions at 2x on a 2-core host starved each other even
    with nothing else running (frames 0.3-0.56 s old, 0.5 m/s crossed by 0.01-0.03 on the truth);
    the loaded case is scripts/bench_loaded.py's."""
    out = tmp_path_factory.mktemp("campaign")
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "campaign.py"),
        "--flights",
        str(CI_FLIGHTS),
        "--jobs",
        "1",
        "--seed",
        str(CI_SEED),
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    report = json.loads((out / "report.json").read_text())
    return last, report, out


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(430)
def test_small_campaign_runs_every_flight_without_hang_and_handles_every_fault(ci_campaign):
    last, report, out = ci_campaign
    assert last["flights"] == CI_FLIGHTS
    assert last["hangs"] == 0
    flights = report["flights"]
    assert len(flights) == CI_FLIGHTS
    assert not [r["index"] for r in flights if r.get("error") or r.get("hung")]
    for r in flights:
        for fault in r.get("faults", []):
            assert fault.get("handled"), (r["index"], fault, r["replay"])
    for png in ("convergence_hist.png", "initial_poses.png", "margins.png"):
        assert (out / png).stat().st_size > 1000
    assert "replay" in (out / "report.md").read_text()


@pytest.mark.integration
@pytest.mark.slow
def test_small_campaign_has_no_violation_within_w_bar(ci_campaign):
    last, report, _ = ci_campaign
    bad = [
        (
            r["index"],
            r["outcome"],
            r.get("crossed"),
            r.get("min_v_margin"),
            r.get("min_edge_px"),
            r["replay"],
        )
        for r in report["flights"]
        if not r["above_w_bar"] and r.get("violation")
    ]
    assert not bad, bad
    assert last["violations"] == 0


def test_the_campaign_flies_the_profile_it_is_given(lim, camera, tmp_path, monkeypatch):
    """``--profile P`` is what the SITL and the companion fly, not only where the draw's bounds
    come from (it flew config/sitl.yaml whatever P was)."""
    import campaign
    import campaign_fly

    other = tmp_path / "other.yaml"
    other.write_text(PROFILE.read_text())
    flown: list[Path] = []

    def fly(out_dir, **kwargs):
        flown.append(kwargs["profile"])
        raise RuntimeError("not flown here")

    monkeypatch.setattr(campaign_fly, "fly", fly)
    argv = ["--flights", "1", "--jobs", "1", "--profile", str(other), "--out", str(tmp_path / "o")]
    assert campaign.main(argv) == 0
    assert flown == [other.resolve()]
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["flights"][0]["outcome"] == "error"
