"""Fly one flight: the real SITL process and the real companion process on their own ports.

Used by ``scripts/fly_paper.py`` (the main job), the integration tests and the campaign. It
starts both with ``python -m``, waits for the companion to finish (or kills both at a
deadline and says so), and judges the flight from the SITL's truth log.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.judge import Verdict, judge  # noqa: E402

PROFILE = ROOT / "config" / "sitl.yaml"
# API, companion, GCS, frames, MPEG-TS, the display link and where it sends (`sitl camera`).
BASE_PORTS = (14580, 14540, 18570, 5600, 5700, 19450, 19410)
PAPER_TARGET = [(0.25, 0.2, 0.0), (-0.25, 0.2, 0.0), (-0.25, -0.2, 0.0), (0.25, -0.2, 0.0)]


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def free_instance(rng: random.Random | None = None) -> int:
    """An --instance number whose UDP ports are all free right now.

    Drawn from 41..80: instance n uses 14540+n (companion) and 14580+n (SITL), so instances 40
    apart share a port, and one flight's SITL could take the port of another flight's companion
    while it restarts (seen in the campaign). Within 40 consecutive numbers, and clear of
    instance 0's ports, no two instances collide."""
    rng = rng or random.Random()
    for _ in range(200):
        n = rng.randint(41, 80)
        if all(_port_free(b + n) for b in BASE_PORTS):
            return n
    raise RuntimeError("no free instance ports")


def terminate(proc: subprocess.Popen[str], timeout: float) -> bool:
    """SIGTERM a running process and wait ``timeout`` s, then SIGKILL; False if killed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return False
    return True


def _niceness(n: int) -> Any:
    """A ``preexec_fn`` setting the child's niceness to ``n`` (None for 0: inherited)."""
    return None if n == 0 else (lambda: os.nice(n))


class _Proc:
    """A child process whose output is collected (and echoed if ``echo``) line by line."""

    def __init__(
        self, name: str, cmd: list[str], log_path: Path, echo: bool, preexec: Any = None
    ) -> None:
        self.name = name
        self.lines: list[str] = []
        self._log = log_path.open("w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            preexec_fn=preexec,
        )  # fmt: skip
        self.ready = threading.Event()
        self._echo = echo
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            self._log.write(line + "\n")
            self._log.flush()
            if self._echo:
                print(f"[{self.name}] {line}", flush=True)
            if '"event": "ready"' in line:
                self.ready.set()
        self._log.close()

    def json_event(self, event: str) -> dict[str, Any] | None:
        for line in reversed(self.lines):
            if line.startswith("{") and f'"event": "{event}"' in line:
                with contextlib.suppress(ValueError):
                    return json.loads(line)
        return None

    def stop(self, timeout: float = 10.0) -> int | None:
        terminate(self.proc, timeout)
        return self.proc.returncode


@dataclass
class FlightResult:
    out_dir: Path
    companion_exit: int | None
    hung: bool
    companion: dict[str, Any] | None
    sitl: dict[str, Any] | None
    verdict: Verdict | None
    notes: list[str] = field(default_factory=list)
    camera: dict[str, Any] | None = None  # `sitl camera`'s stopped line, when it was the camera


def transition_time(summary: dict[str, Any] | None, state: str, last: bool = False) -> float | None:
    """Autopilot time (s) of the first (or last) transition into ``state``."""
    if not summary:
        return None
    times = [tr["t"] for tr in summary.get("transitions", []) if tr["to"] == state]
    if not times:
        return None
    return times[-1] if last else times[0]


class FlightControl:
    """What a fault-injecting hook can do mid-flight: wait for the companion to reach a
    supervisor state, send the SITL a command on its GCS link, kill and restart the companion,
    send garbage to the companion's port. ``quota``: the companion runs in that CPU quota
    (:class:`cpu_quota.CpuQuota`)."""

    def __init__(self, out_dir: Path, profile: Path, instance: int, sitl: _Proc, echo: bool,
                 companion_args: tuple[str, ...], quota: Any = None) -> None:  # fmt: skip
        self.out_dir = out_dir
        self.profile = profile
        self.instance = instance
        self.sitl = sitl
        self.echo = echo
        self.companion_args = companion_args
        self.companion: _Proc | None = None
        self.runs = 0
        self._gcs: Any = None
        self.quota = quota

    def start_companion(self) -> _Proc:
        self.runs += 1
        log_dir = self.out_dir if self.runs == 1 else self.out_dir / f"run{self.runs}"
        log_dir.mkdir(parents=True, exist_ok=True)
        cmd = [
            sys.executable, "-m", "companion", "run", "--profile", str(self.profile),
            "--instance", str(self.instance), "--log-dir", str(log_dir), *self.companion_args,
        ]  # fmt: skip
        join = self.quota.join if self.quota is not None else None
        self.companion = _Proc(
            f"companion{self.runs}", cmd, log_dir / "companion.out", self.echo, join
        )
        self.log_dir = log_dir
        return self.companion

    def wait_state(self, state: str, timeout_s: float = 60.0) -> None:
        """Block until the running companion logs a transition into ``state``."""
        assert self.companion is not None
        needle = f"-> {state} "
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(needle in line for line in self.companion.lines):
                return
            if self.companion.proc.poll() is not None:
                raise RuntimeError(f"companion exited before reaching {state}")
            time.sleep(0.02)
        raise TimeoutError(f"companion did not reach {state} within {timeout_s} s")

    def kill_companion(self) -> None:
        assert self.companion is not None
        self.companion.proc.kill()
        self.companion.proc.wait()

    def gcs(self) -> Any:
        """A pymavlink connection to the SITL's GCS link (its bound port 18570 + N)."""
        if self._gcs is None:
            from pymavlink import mavutil

            self._gcs = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{18570 + self.instance}", source_system=250,
                source_component=190, dialect="common",
            )  # fmt: skip
        return self._gcs

    def sitl_command(self, command: int, *params: float, component: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs().mav.command_long_send(1 + self.instance, component, command, 0, *p)

    def garbage_to_companion(self, count: int = 2000, seed: int = 0) -> None:
        rng = random.Random(seed)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(count):
                s.sendto(rng.randbytes(rng.randint(1, 280)), ("127.0.0.1", 14540 + self.instance))

    def close(self) -> None:
        if self._gcs is not None:
            self._gcs.close()
        if self.quota is not None:
            self.quota.close()


def fly(
    out_dir: Path,
    *,
    scenario: str = "paper",
    speed: float = 5.0,
    sitl_args: tuple[str, ...] = (),
    companion_args: tuple[str, ...] = (),
    profile: Path = PROFILE,
    timeout_s: float = 120.0,
    instance: int | None = None,
    echo: bool = False,
    during: Any = None,
    camera_follow: tuple[str, ...] | None = None,
    companion_cpu_quota: float | None = None,
    sitl_nice: int = 0,
) -> FlightResult:
    """Run one flight to the companion's exit (or ``timeout_s`` wall seconds) and judge it.

    ``during(ctl: FlightControl)`` may act mid-flight (inject faults, restart the companion);
    it runs in this thread once both processes are up. The flight is judged on the last
    companion's logs.

    ``companion_cpu_quota``: the companion runs in a CPU quota of that fraction of one CPU
    (:mod:`cpu_quota`, a cgroup: root only). ``sitl_nice``: the SITL's niceness (below 0:
    root only), so that a load meant for the companion does not starve the simulated vehicle,
    whose autopilot has a processor of its own.

    ``camera_follow``: the SITL runs ``--no-camera`` (its truth log in ``truth_sitl.csv``) and
    ``sitl camera ... --instance N`` with these arguments is the companion's camera; the flight
    is judged on ITS truth log (``truth.csv``), as a flight against another simulator is.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    n = free_instance() if instance is None else instance
    truth = out_dir / "truth.csv"
    sitl_truth = truth if camera_follow is None else out_dir / "truth_sitl.csv"
    extra = () if camera_follow is None else ("--no-camera",)
    sitl_cmd = [
        sys.executable, "-m", "sitl", "--profile", str(profile), "--scenario", scenario,
        "--speed", str(speed), "--instance", str(n), "--truth-log", str(sitl_truth), *sitl_args,
        *extra,
    ]  # fmt: skip
    sitl = _Proc("sitl", sitl_cmd, out_dir / "sitl.out", echo, _niceness(sitl_nice))
    notes: list[str] = []
    if not sitl.ready.wait(30):
        sitl.stop()
        raise RuntimeError("SITL did not start:\n" + "\n".join(sitl.lines[-20:]))
    camera = None
    if camera_follow is not None:
        camera_cmd = [
            sys.executable, "-m", "sitl", "camera", "--profile", str(profile),
            "--instance", str(n), "--truth-log", str(truth), *camera_follow,
        ]  # fmt: skip
        camera = _Proc("camera", camera_cmd, out_dir / "camera.out", echo)
        if not camera.ready.wait(60):
            camera.stop()
            sitl.stop()
            raise RuntimeError("sitl camera did not start:\n" + "\n".join(camera.lines[-20:]))
    quota = None
    if companion_cpu_quota is not None:
        from cpu_quota import CpuQuota

        quota = CpuQuota(companion_cpu_quota, f"companion-{n}")
    ctl = FlightControl(out_dir, profile, n, sitl, echo, companion_args, quota)
    ctl.start_companion()
    hung = False
    t_end = time.monotonic() + timeout_s
    try:
        if during is not None:
            during(ctl)
        assert ctl.companion is not None
        try:
            ctl.companion.proc.wait(timeout=max(1.0, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            hung = True
            notes.append(f"companion still running after {timeout_s} s: killed")
            ctl.companion.proc.kill()
            ctl.companion.proc.wait()
    finally:
        comp_exit = ctl.companion.stop() if ctl.companion is not None else None
        ctl.close()
        time.sleep(0.2)
        if camera is not None:
            camera.stop()
        sitl.stop()
    comp = ctl.companion
    summary = comp.json_event("companion_done") if comp is not None else None
    sitl_summary = sitl.json_event("stopped")
    verdict = None
    if truth.exists():
        start = transition_time(summary, "servoing")
        end = transition_time(summary, "finishing") or transition_time(summary, "done", last=True)
        conv = transition_time(summary, "converged")
        verdict = judge(truth, ctl.log_dir / "flight.csv", (start, end), conv, PAPER_TARGET)
    camera_summary = camera.json_event("stopped") if camera is not None else None
    return FlightResult(
        out_dir, comp_exit, hung, summary, sitl_summary, verdict, notes, camera_summary
    )


def derived_profile(out_dir: Path, changes: dict[str, Any], base: Path = PROFILE) -> Path:
    """A copy of ``base`` with dotted keys changed (``{"control.output.mode": "velocity"}``),
    its design file made absolute so the copy works from ``out_dir``."""
    import yaml

    doc = yaml.safe_load(base.read_text())
    design = Path(doc["control"]["design_file"])
    if not design.is_absolute():
        doc["control"]["design_file"] = str((base.parent / design).resolve())
    for key, value in changes.items():
        node = doc
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "profile.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path
