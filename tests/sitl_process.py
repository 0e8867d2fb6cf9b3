"""Start the real SITL as a separate process on free ports, for the integration tests.

Nothing here simulates anything: it runs ``python -m sitl`` exactly as a user would and waits
for its ``ready`` line, so the tests talk to it over real UDP sockets on loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from flightlib import PROFILE, ROOT, free_instance, terminate

__all__ = [
    "PROFILE",
    "ROOT",
    "FollowerProcess",
    "SitlProcess",
    "free_instance",
    "json_event",
    "running_sitl",
    "start_camera_follower",
    "start_sitl",
]


@dataclass
class SitlProcess:
    proc: subprocess.Popen[str]
    instance: int
    ready: dict
    lines: list[str] = field(default_factory=list)

    @property
    def system_id(self) -> int:
        return int(self.ready["system_id"])

    @property
    def api_port(self) -> int:
        """The local port a client listens on (the SITL sends its API link there)."""
        return 14540 + self.instance

    @property
    def frame_port(self) -> int:
        return 5600 + self.instance

    def stop(self, timeout: float = 10.0) -> dict | None:
        """SIGTERM, wait, return the ``stopped`` summary line (or None if it had to be killed)."""
        if not terminate(self.proc, timeout):
            return None
        return json_event(self.lines, "stopped")


@dataclass
class FollowerProcess:
    """A running ``sitl camera`` (stdout and stderr merged into ``lines``)."""

    proc: subprocess.Popen[str]
    ready: dict
    lines: list[str] = field(default_factory=list)

    def stop(self, timeout: float = 10.0) -> dict | None:
        """SIGTERM, wait, return the ``stopped`` summary line (or None if it had to be killed)."""
        if not terminate(self.proc, timeout):
            return None
        return json_event(self.lines, "stopped")

    def saw(self, text: str) -> bool:
        return any(text in line for line in self.lines)


def json_event(lines: list[str], event: str) -> dict | None:
    """The last JSON line of ``event`` in ``lines``."""
    for line in reversed(lines):
        with contextlib.suppress(ValueError):
            doc = json.loads(line)
            if isinstance(doc, dict) and doc.get("event") == event:
                return doc
    return None


def _launch(
    cmd: list[str], timeout: float, what: str
) -> tuple[subprocess.Popen[str], dict, list[str]]:
    """Start ``cmd`` in the repository, collect its output, wait for its ``ready`` line."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    lines: list[str] = []
    got_ready = threading.Event()
    ready: dict = {}

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if not got_ready.is_set() and line.startswith("{"):
                with contextlib.suppress(ValueError):
                    doc = json.loads(line)
                    if doc.get("event") == "ready":
                        ready.update(doc)
                        got_ready.set()

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout
    while not got_ready.wait(0.05):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"{what} did not start:\n" + "\n".join(lines[-30:]))
    return proc, ready, lines


def start_camera_follower(*args: str, timeout: float = 60.0) -> FollowerProcess:
    """Run ``python -m sitl camera --profile config/sitl.yaml ...`` and wait for its ready line."""
    cmd = [sys.executable, "-m", "sitl", "camera", "--profile", str(PROFILE), *args]
    proc, ready, lines = _launch(cmd, timeout, "sitl camera")
    return FollowerProcess(proc, ready, lines)


def start_sitl(
    *args: str,
    scenario: str = "ground",
    speed: float = 1.0,
    instance: int | None = None,
    timeout: float = 30.0,
) -> SitlProcess:
    """Run ``python -m sitl --profile config/sitl.yaml ...`` and wait for its ready line."""
    n = free_instance() if instance is None else instance
    cmd = [
        sys.executable,
        "-m",
        "sitl",
        "--profile",
        str(PROFILE),
        "--scenario",
        scenario,
        "--speed",
        str(speed),
        "--instance",
        str(n),
        *args,
    ]
    proc, ready, lines = _launch(cmd, timeout, "SITL")
    return SitlProcess(proc, n, ready, lines)


@contextlib.contextmanager
def running_sitl(*args: str, **kwargs: object) -> Iterator[SitlProcess]:
    sitl = start_sitl(*args, **kwargs)  # type: ignore[arg-type]
    try:
        yield sitl
    finally:
        sitl.stop()
