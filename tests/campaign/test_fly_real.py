"""The real-autopilot harness's parts that need no autopilot: the draw, the namespace test,
the autopilots' command lines."""

from __future__ import annotations

from pathlib import Path

import fly_real
import numpy as np
import pytest
import real_autopilots as ra

from sitl.camera.pinhole import min_edge_px, project_points, quaternion_from_euler
from sitl.cli import load_config

PROFILE = Path(fly_real.ROOT) / "config" / "px4-sih.yaml"


def test_every_draw_sees_the_whole_target_20_px_inside_at_its_height() -> None:
    world = load_config(PROFILE, [])
    cam, target = world.camera, np.asarray(world.target.points_m, dtype=float)
    f_px = cam.focal_length_m / cam.pixel_size_m / cam.binning
    edges = []
    for i in range(200):
        d = fly_real.draw(3, i, cam, target, world.target.disc_radius_m)
        assert 2.0 <= d.height_m <= 4.0
        points = target + np.array([d.target_ne[0], d.target_ne[1], 0.0])
        px, depth = project_points(
            points, (0.0, 0.0, -d.height_m), quaternion_from_euler(0, 0, 0), cam
        )
        disc_px = f_px * world.target.disc_radius_m / d.height_m
        edges.append(min_edge_px(px, depth, cam) - disc_px)
    assert min(edges) >= fly_real.EDGE_PX - 1e-6
    assert min(edges) < fly_real.EDGE_PX + 15  # the draws reach the edge of what is allowed
    assert fly_real.draw(3, 7, cam, target, 0.03) == fly_real.draw(3, 7, cam, target, 0.03)


def test_this_test_runs_outside_a_private_network_namespace() -> None:
    assert not ra.in_private_netns()  # the host has more than loopback


def test_the_autopilots_command_lines(tmp_path: Path) -> None:
    build = tmp_path / "PX4" / "build" / "px4_sitl_default"
    (build / "bin").mkdir(parents=True)
    (build / "etc").mkdir()
    px4 = ra.px4(build / "bin" / "px4", tmp_path / "wd")
    assert px4.env == {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    assert px4.cmd[-1] == str((build / "etc").resolve()) and px4.source == "px4_sih"
    with pytest.raises(FileNotFoundError):
        ra.arducopter(tmp_path / "ardupilot" / "build" / "sitl" / "bin" / "arducopter", tmp_path)
    parm = tmp_path / "copter.parm"
    parm.write_text("FLTMODE1 7\n")
    copter = ra.arducopter(tmp_path / "arducopter", tmp_path / "wd", parm)
    defaults = copter.cmd[copter.cmd.index("--defaults") + 1].split(",")
    # The harness's RC must not switch modes (FLTMODE1 is CIRCLE in ArduPilot's copter.parm).
    assert defaults[0] == str(parm) and Path(defaults[1]).read_text() == "FLTMODE_CH 0\n"
    cmd = ra.follower_cmd(px4, PROFILE, tmp_path / "truth.csv", (-1.5, 0.25))
    assert "--target-ned=-1.5000,0.2500" in cmd  # a negative north offset is not an option
