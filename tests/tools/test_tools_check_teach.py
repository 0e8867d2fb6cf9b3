"""``companion check`` and ``companion teach`` against the real SITL process, hovering at rest
at the desired pose (scenario ``desired``: (0, 0, -1) m, yaw 0, no disturbance)."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import pytest
import yaml
from sitl_process import PROFILE, free_instance, running_sitl

from companion.check import main as check_main
from companion.desired import load_taught
from companion.link.config import load_link_config
from companion.profile import load_profile
from companion.teach import main as teach_main

A_STAR = 3.2144e-6  # docs/model.md section 3: a at the desired pose, lambda = 2.8 mm

pytestmark = pytest.mark.timeout(60)


# check and teach read the features at the desired pose: the vehicle holds it on the truth
# here, not on an estimate whose errors (baro, velocity bias) move it off by decimetres.
TRUTH_TELEMETRY = ("--set", "estimator.enabled=false")


@pytest.fixture(scope="module")
def sitl():
    with running_sitl(*TRUTH_TELEMETRY, scenario="desired", speed=2.0) as s:
        yield s


def _last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_check_reports_link_camera_and_detection(sitl, capsys) -> None:
    code = check_main(["--profile", str(PROFILE), "--instance", str(sitl.instance)])
    report = _last_json(capsys)
    assert code == 0, report
    link, cam, det = report["link"], report["camera"], report["detection"]
    assert link["autopilot"] == "MAV_AUTOPILOT_PX4" and link["system_id"] == sitl.system_id
    assert link["mode"] == "AUTO.LOITER" and link["armed"] is True
    assert 1.2 < link["clock_rate"] < 2.2  # the SITL runs at 2x (less when the machine is busy)
    # The streams come at the rates the profile asks for (autopilot clock), measured over a
    # window long enough for the slowest (HOME_POSITION, 0.5 Hz); the SITL's own 1 Hz ones
    # at 1 Hz, whatever the window's edges.
    wanted = load_link_config(PROFILE).stream_rates_hz
    for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
        assert link["rates_hz"][name] == pytest.approx(wanted[name], rel=0.15), name
    # Three or four HOME_POSITIONs in the window, one of them perhaps the answer to the link's
    # own REQUEST_MESSAGE at connect: 0.5-0.67 Hz.
    assert 0.45 <= link["rates_hz"]["HOME_POSITION"] <= 0.7
    for name in ("SYSTEM_TIME", "GPS_RAW_INT"):
        assert link["rates_hz"][name] == pytest.approx(1.0, rel=0.05), name
    assert cam["resolution_px"] == [648, 486] and cam["binning"] == 4
    assert 7.0 < cam["frame_rate_hz"] < 11.0  # 10 Hz of SITL time; a busy reader skips some
    assert det["found"] and det["points"] == 4
    assert det["s"] == pytest.approx([0, 0, 1, 0], abs=0.01)


def test_teach_at_the_desired_pose_reproduces_a_star(sitl, tmp_path: Path, capsys) -> None:
    out = tmp_path / "taught.yaml"
    argv = ["--profile", str(PROFILE), "--instance", str(sitl.instance), "--out", str(out)]
    code = teach_main([*argv, "--frames", "15"])
    printed = _last_json(capsys)
    assert code == 0, printed
    doc = yaml.safe_load(out.read_text())
    assert doc["a_star_m2"] == pytest.approx(A_STAR, rel=0.01)
    assert doc["frames"] == 15
    assert 0 < doc["spread"]["a_std_m2"] < 0.01 * A_STAR  # noisy frames, a steady vehicle
    assert doc["s_star"] == pytest.approx([0, 0, 1, 0], abs=0.01)
    assert doc["taught_at_utc"] and doc["autopilot_time_s"] > 0
    taught = load_taught(out)  # what the profile's desired.taught_file loads
    assert taught.a_star_m2 == doc["a_star_m2"] and taught.frames == 15


def test_teach_writes_json_when_asked(sitl, tmp_path: Path, capsys) -> None:
    out = tmp_path / "taught.json"
    argv = ["--profile", str(PROFILE), "--instance", str(sitl.instance), "--out", str(out)]
    assert teach_main([*argv, "--frames", "3"]) == 0
    assert json.loads(out.read_text())["frames"] == 3


def _quick_profile(tmp_path: Path) -> Path:
    doc = yaml.safe_load(PROFILE.read_text())
    doc["link"]["connect_timeout_s"] = 0.5
    doc["vision"]["source"]["timeout_s"] = 0.2
    doc["control"]["design_file"] = str(PROFILE.parent / "design" / "sitl.json")
    path = tmp_path / "quick.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_nothing_answering_exits_1(tmp_path: Path, capsys) -> None:
    profile = _quick_profile(tmp_path)
    n = str(free_instance())
    argv = ["--profile", str(profile), "--instance", n, "--timeout", "0.5"]
    assert check_main([*argv, "--duration", "0.3"]) == 1
    report = _last_json(capsys)
    assert not report["ok"] and not report["link"]["found"] and not report["camera"]["found"]
    assert teach_main([*argv, "--out", str(tmp_path / "t.yaml")]) == 1
    assert not (tmp_path / "t.yaml").exists()


def test_check_ends_at_once_without_a_link(tmp_path: Path, capsys) -> None:
    # A port taken: the link's error at once, exit 1 (it waited for frames 10 s more).
    profile = _quick_profile(tmp_path)
    n = free_instance()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("0.0.0.0", 14540 + n))
        start = time.monotonic()
        assert check_main(["--profile", str(profile), "--instance", str(n)]) == 1
        assert time.monotonic() - start < 4.0  # the frames wait was 10 s
    report = _last_json(capsys)
    assert "in use" in report["link"]["error"] and not report["camera"]["found"]
    # No autopilot: one connect timeout (0.5 s here), not one more waiting for frames.
    start = time.monotonic()
    assert check_main(["--profile", str(profile), "--instance", str(n)]) == 1
    assert time.monotonic() - start < 5.0
    assert "HEARTBEAT" in _last_json(capsys)["link"]["error"]


def test_bad_profile_exits_2(tmp_path: Path, capsys) -> None:
    bad = _quick_profile(tmp_path)
    doc = yaml.safe_load(bad.read_text())
    doc["desired"]["height_m"] = -1.0
    bad.write_text(yaml.safe_dump(doc))
    assert check_main(["--profile", str(bad)]) == 2
    assert "desired.height_m" in capsys.readouterr().err
    assert check_main(["--profile", str(PROFILE), "--duration", "0"]) == 2
    assert teach_main(["--profile", str(bad)]) == 2
    assert "desired.height_m" in capsys.readouterr().err


def test_check_through_a_video_stream_as_on_hardware(tmp_path: Path, capsys) -> None:
    # The hardware profiles read `video` sources; the SITL's MPEG-TS stream is one (its port
    # gets the instance added, as the profile's udp:// URI does).
    doc = yaml.safe_load(PROFILE.read_text())
    doc["vision"]["source"] = {
        "kind": "video",
        "uri": "udp://127.0.0.1:5700",
        "timeout_s": 2.0,
        "capture_latency_s": 0.1,
    }
    doc["control"]["design_file"] = str(PROFILE.parent / "design" / "sitl.json")
    profile = tmp_path / "video.yaml"
    profile.write_text(yaml.safe_dump(doc))
    mpegts = "camera.mpegts_url=udp://127.0.0.1:5700?pkt_size=1316"
    with running_sitl("--set", mpegts, *TRUTH_TELEMETRY, scenario="desired", speed=1.0) as s:
        argv = [
            "--profile",
            str(profile),
            "--instance",
            str(s.instance),
            "--duration",
            "2",
            "--timeout",
            "20",
        ]  # FFmpeg may take seconds to lock onto the stream
        code = check_main(argv)
    report = _last_json(capsys)
    assert code == 0, report
    assert report["camera"]["resolution_px"] == [648, 486]
    assert report["detection"]["s"] == pytest.approx([0, 0, 1, 0], abs=0.01)


def test_teach_prints_the_taught_file_the_profile_finds(
    sitl, tmp_path: Path, capsys, monkeypatch
) -> None:
    # The profile names its taught file relative to its own directory, not to the shell's.
    (tmp_path / "config").mkdir()
    profile = _quick_profile(tmp_path).rename(tmp_path / "config" / "rig.yaml")
    monkeypatch.chdir(tmp_path)
    argv = ["--profile", "config/rig.yaml", "--instance", str(sitl.instance), "--frames", "3"]
    assert teach_main(argv) == 0
    out = capsys.readouterr().out
    hint = next(line for line in out.splitlines() if line.startswith("to fly it:"))
    value = hint.split("taught_file: ")[1].split("`")[0]
    assert value == "rig.taught.yaml", hint
    doc = yaml.safe_load(profile.read_text())
    doc["desired"] = {**doc["desired"], "a_star_m2": None, "taught_file": value}
    profile.write_text(yaml.safe_dump(doc))
    assert load_profile(profile).desired.taught_file == str(tmp_path / "config" / value)
    outside = tmp_path / "elsewhere.yaml"  # outside the profile's directory: absolute
    assert teach_main([*argv, "--out", str(outside)]) == 0
    assert f"taught_file: {outside}`" in capsys.readouterr().out
