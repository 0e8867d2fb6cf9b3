"""Real-image visibility: the target points through the attitude implied by h (beyond the paper)."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from companion.control import closed_loop as cl
from companion.control import visibility as vis
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.nmpc import RobustNMPC


@pytest.fixture(scope="module")
def camera(profile):
    control, _ = profile
    return control.visibility.camera


def test_roll_of_8_7_degrees_puts_a_point_56_px_outside(camera) -> None:
    geom = vis.image_geometry(camera, 0.0, 0.0)
    level = vis.pixels(S0, np.zeros(4), geom, 1.0)
    rolled = vis.pixels(S0, np.array([0.0, 1.5, 0.0, 0.0]), geom, 1.0)
    assert vis.outside_px(level, camera.sensor_px) < -300  # well inside when level
    assert vis.outside_px(rolled, camera.sensor_px) == pytest.approx(56.3, abs=0.5)
    roll = np.degrees(np.arcsin(1.5 / np.hypot(1.5, 9.8)))
    assert roll == pytest.approx(8.7, abs=0.01)


def test_level_projection_is_the_virtual_image(camera) -> None:
    # Zero tilt: the real image is the virtual one, whose centroid is lambda (s1, s2)/s3.
    geom = vis.image_geometry(camera, 0.0, 0.0)
    pix = vis.pixels(S0, np.zeros(4), geom, 1.0)
    centroid = pix.mean(axis=0) - np.array(geom.centre_px)
    np.testing.assert_allclose(centroid / geom.f_px, S0[:2] / S0[2], rtol=1e-12)


def test_casadi_and_numpy_constraints_agree(camera) -> None:
    geom = vis.image_geometry(camera, 0.0, 20.0)
    x = ca.SX.sym("x", 7)
    u = ca.SX.sym("u", 4)
    fn = ca.Function("v", [x, u], [ca.vertcat(*vis.aggregated_terms(x, u, geom, 1.0, ca, 200.0))])
    rng = np.random.default_rng(0)
    for _ in range(20):
        xx = S0 + rng.uniform(-0.3, 0.3, 7)
        uu = rng.uniform(-2, 2, 4)
        np.testing.assert_allclose(
            np.array(fn(xx, uu)).ravel(),
            vis.aggregated_terms(xx, uu, geom, 1.0, np, 200.0),
            rtol=1e-10,
        )


def test_aggregated_constraint_is_conservative(camera) -> None:
    # <= 0 for the smooth form implies every point is inside the margin window.
    geom = vis.image_geometry(camera, 0.0, 20.0)
    rng = np.random.default_rng(1)
    w, h = camera.sensor_px
    for _ in range(500):
        x = S0 + rng.uniform(-0.6, 0.6, 7) * np.array([1, 1, 1, 1, 0, 0, 0])
        u = rng.uniform(-2, 2, 4)
        g = np.array(vis.aggregated_terms(x, u, geom, 1.0, np, 200.0))
        pix = vis.pixels(x, u, geom, 1.0)
        if np.all(g <= 0):
            assert np.all((pix >= 20) & (pix <= np.array([w - 20, h - 20])))


def test_disc_rows_keep_each_whole_disc_inside_the_window(camera) -> None:
    # With discs, a point counts as inside only if its disc's image (radius f r / z^c px)
    # is: each row is the centre's row moved out by exactly that radius.
    assert camera.disc_radius_m == pytest.approx(0.03)  # from the profile's target section
    centres = vis.image_geometry(camera, 0.0, 20.0)
    discs = vis.image_geometry(camera, 0.0, 20.0, discs=True)
    rng = np.random.default_rng(2)
    w, h = camera.sensor_px
    kept_out = 0
    for _ in range(500):
        x = S0 + rng.uniform(-0.6, 0.6, 7) * np.array([1, 1, 1, 1, 0, 0, 0])
        u = rng.uniform(-2, 2, 4)
        pix = vis.pixels(x, u, discs, 1.0)
        zc = np.array([p[2] for p in vis.points_camera(x, u, discs, 1.0, np)])
        radius_px = discs.f_px * 0.03 / zc
        exact = np.array(vis.constraint_terms(x, u, discs, 1.0, np)).reshape(-1, 4)
        plain = np.array(vis.constraint_terms(x, u, centres, 1.0, np)).reshape(-1, 4)
        # In the division-free form the shift is r (m) on every row of every point.
        np.testing.assert_allclose(exact - plain, 0.03, rtol=1e-12)
        lo, hi = pix - radius_px[:, None], pix + radius_px[:, None]
        whole = np.all((lo >= 20) & (hi <= np.array([w - 20, h - 20])))
        assert np.all(exact <= 0) == whole
        g = np.array(vis.aggregated_terms(x, u, discs, 1.0, np, 200.0))
        if np.all(g <= 0):
            assert whole
        kept_out += whole != np.all(plain <= 0)
    assert kept_out > 0  # some centres inside the window whose discs are not


def _run(config, design, camera, enabled: bool):
    cfg = dataclasses.replace(
        config, visibility=dataclasses.replace(config.visibility, enabled=enabled)
    )
    nmpc = RobustNMPC(cfg, design)
    geom = vis.image_geometry(camera, 0.0, 0.0)
    return cl.simulate(
        nmpc.solve,
        S0,
        steps=70,  # 7 s: descending 2 m at the profile's 0.45 m/s takes 4.5 s
        delta_s=cfg.delta_s,
        z_star=1.0,
        x_max=cfg.bounds.x_max,
        geometry=geom,
        sensor_px=camera.sensor_px,
    )


def test_closed_loop_keeps_the_target_in_the_real_image_only_with_the_constraint(
    profile, design, camera
) -> None:
    control, _ = profile
    assert control.visibility.enabled  # on in the SITL profile
    with_it = _run(control, design, camera, True)
    without = _run(control, design, camera, False)
    # worst_px: largest distance of a point outside the sensor over every fine plant step.
    assert with_it.worst_px.max() < 0, "a target point left the real image"
    assert without.worst_px.max() > 100, "expected the unconstrained loop to lose the target"
    assert not with_it.used_fallback.any()
    assert with_it.max_x_excess <= 0
    # Both still converge to the desired pose.
    for run in (with_it, without):
        assert np.linalg.norm(run.x[-1] - np.array([0, 0, 1, 0, 0, 0, 0])) < 0.05


def test_sitl_profile_under_disturbance_keeps_x_u_and_the_image(profile, design, camera) -> None:
    control, _ = profile
    nmpc = RobustNMPC(control, design)
    geom = vis.image_geometry(camera, 0.0, 0.0)
    for seed in range(5):
        nmpc.reset()
        run = cl.simulate(
            nmpc.solve,
            S0,
            steps=60,
            delta_s=control.delta_s,
            z_star=1.0,
            x_max=control.bounds.x_max,
            geometry=geom,
            sensor_px=camera.sensor_px,
            disturbance=cl.random_ball(control.w_bar, seed, hold_s=0.05),
        )
        assert run.max_x_excess <= 0
        assert np.all(np.abs(run.u) <= control.bounds.u_max + 1e-9)
        assert run.worst_px.max() < 0
        assert not run.used_fallback.any()
