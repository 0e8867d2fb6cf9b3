"""How `scripts/fly_real.py` starts a real autopilot's SITL: PX4 (its SIH quadrotor) or
ArduCopter (its built-in physics), and the follower camera that renders the target from that
simulator's ground truth (`sitl camera`).

Each runs in the flight's own directory; the whole flight runs in a private network namespace
(the autopilots bind 0.0.0.0 and use fixed ports), so only one flight runs at a time there.
Ports, as each autopilot has them by default:

- PX4 SIH: API link 14580 -> 127.0.0.1:14540 (the companion), GCS link 18570 -> 14550, SIH
  display link 19450 -> 19410 (HIL_STATE_QUATERNION: the truth, about 25 Hz).
- ArduCopter: SERIAL0 on TCP 5760 (the companion connects, as MAVProxy would), SERIAL1 a UDP
  client to 127.0.0.1:14551 (the follower asks it for SIM_STATE), SERIAL2 a UDP client to
  127.0.0.1:14552 (this harness: the RC sticks are centred once it flies), RC in on UDP 5501.
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# ArduPilot SITL's default home (CMAC) faces 353 deg; 0 keeps the vehicle's heading north, the
# target's orientation in the profile.
ARDUPILOT_HOME = "-35.363261,149.165230,584,0"
RC_PORT = 5501  # ArduPilot SITL's RC input: 8 or 16 little-endian uint16 PWM values
RC_CENTRE = (1500, 1500, 1500, 1500, 1000, 1000, 1000, 1000)


@dataclass(frozen=True)
class Autopilot:
    """One autopilot SITL: its command line, environment and what the follower listens on."""

    name: str  # "px4" or "arducopter"
    cmd: tuple[str, ...]
    env: dict[str, str]
    follow_url: str  # the truth's link, for `sitl camera --follow`
    source: str  # `sitl camera --source`
    status_url: str | None  # HEARTBEAT / EXTENDED_SYS_STATE for the truth log's mode columns
    link_url: str  # the companion's link.url
    monitor_url: str | None  # this harness's own link (ArduCopter: to centre the sticks)


def px4(binary: Path, workdir: Path) -> Autopilot:
    """PX4 SIH: ``PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim px4 -d -w WORKDIR ETC``,
    with ETC the build's ``etc`` beside ``bin/px4``."""
    etc = binary.resolve().parent.parent / "etc"
    if not etc.is_dir():
        raise FileNotFoundError(f"no {etc} beside the PX4 binary {binary}")
    env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    return Autopilot(
        name="px4",
        cmd=(str(binary), "-d", "-w", str(workdir), str(etc)),
        env=env,
        follow_url="udpin://0.0.0.0:19410",
        source="px4_sih",
        status_url="udpin://0.0.0.0:14550",
        link_url="udpin://0.0.0.0:14540",
        monitor_url=None,
    )


def arducopter(binary: Path, workdir: Path, defaults: Path | None = None) -> Autopilot:
    """ArduCopter SITL, quad '+': ``arducopter --model + --defaults copter.parm`` with its
    serial ports as above; ``defaults`` null = ``Tools/autotest/default_params/copter.parm``
    of the tree the binary was built in (``build/sitl/bin/arducopter``)."""
    if defaults is None:
        defaults = binary.resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    if not defaults.is_file():
        raise FileNotFoundError(f"no ArduCopter defaults file {defaults} (give --defaults)")
    # The harness's RC (centred sticks, RC_PORT) must not be a mode switch: copter.parm's
    # FLTMODE1 is CIRCLE, which channel 5 at 1000 us selected as soon as RC arrived, and the
    # companion's arm in GUIDED was then refused.
    workdir.mkdir(parents=True, exist_ok=True)
    harness = workdir / "harness.parm"
    harness.write_text("FLTMODE_CH 0\n")
    cmd = (
        str(binary), "--model", "+", "--speedup", "1", "--defaults", f"{defaults},{harness}",
        "--home", ARDUPILOT_HOME, "-I0",
        "--serial1", "udpclient:127.0.0.1:14551", "--serial2", "udpclient:127.0.0.1:14552",
    )  # fmt: skip
    return Autopilot(
        name="arducopter",
        cmd=cmd,
        env={},
        follow_url="udpin://0.0.0.0:14551",
        source="sim_state",
        status_url=None,
        link_url="tcp://127.0.0.1:5760",
        monitor_url="udpin:0.0.0.0:14552",
    )


def start(ap: Autopilot, workdir: Path) -> subprocess.Popen[bytes]:
    """The autopilot's process, its output in ``workdir/autopilot.out``."""
    workdir.mkdir(parents=True, exist_ok=True)
    out = (workdir / "autopilot.out").open("wb")
    return subprocess.Popen(
        ap.cmd,
        cwd=workdir,
        env=dict(os.environ, **ap.env),
        stdout=out,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )


def set_px4_params(
    binary: Path, workdir: Path, params: dict[str, str], timeout_s: float = 15.0
) -> None:
    """Set PX4 parameters through its own shell client (``px4-param set``, beside ``px4``),
    retried until the daemon it talks to is up; raises RuntimeError after ``timeout_s``."""
    client = binary.resolve().parent / "px4-param"
    for name, value in params.items():
        end = time.monotonic() + timeout_s
        while True:
            proc = subprocess.run(
                [str(client), "set", name, value], cwd=workdir, capture_output=True, text=True,
                timeout=10, check=False,
            )  # fmt: skip
            if proc.returncode == 0:
                break
            if time.monotonic() > end:
                raise RuntimeError(f"px4-param set {name} {value}: {proc.stdout}{proc.stderr}")
            time.sleep(0.5)


def follower_cmd(
    ap: Autopilot, profile: Path, truth: Path, target_ne: tuple[float, float]
) -> list[str]:
    """`sitl camera` following ``ap``'s truth, the target ``target_ne`` (m) from home."""
    cmd = [
        sys.executable, "-m", "sitl", "camera", "--profile", str(profile),
        "--follow", ap.follow_url, "--source", ap.source, "--truth-log", str(truth),
        f"--target-ned={target_ne[0]:.4f},{target_ne[1]:.4f}",
    ]  # fmt: skip
    if ap.status_url is not None:
        cmd += ["--status", ap.status_url]
    return cmd


def send_rc(sock: socket.socket, pwm: tuple[int, ...] = RC_CENTRE) -> None:
    """One RC frame to ArduPilot SITL's RC input (channels 1-8: roll, pitch, throttle, yaw)."""
    sock.sendto(struct.pack(f"<{len(pwm)}H", *pwm), ("127.0.0.1", RC_PORT))


def in_private_netns() -> bool:
    """True when this process's network namespace has only loopback (as `unshare -n` makes;
    /proc/net/dev is the calling process's namespace's, /sys/class/net the mount's)."""
    try:
        lines = Path("/proc/net/dev").read_text().splitlines()[2:]
    except OSError:
        return False
    return [line.split(":")[0].strip() for line in lines] == ["lo"]
