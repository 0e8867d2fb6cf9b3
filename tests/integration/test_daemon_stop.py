"""How ``companion run`` ends: SIGINT before the link connected exits at once with 0, and a
stop after it (a normal end) logs no error."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from sitl_process import PROFILE, ROOT, free_instance, running_sitl

pytestmark = pytest.mark.integration


class Companion:
    """``companion run`` in a child process, its stderr (the log) collected line by line."""

    def __init__(self, instance: int) -> None:
        cmd = [sys.executable, "-m", "companion", "run", "--profile", str(PROFILE),
               "--instance", str(instance)]  # fmt: skip
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
        )
        self.lines: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, needle: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(needle in line for line in self.lines):
            assert self.proc.poll() is None, "\n".join(self.lines)
            assert time.monotonic() < deadline, f"no {needle!r}:\n" + "\n".join(self.lines)
            time.sleep(0.02)

    def interrupt(self, timeout_s: float) -> tuple[int, float]:
        """SIGINT; (exit status, wall seconds to exit)."""
        start = time.monotonic()
        self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError("still running:\n" + "\n".join(self.lines)) from None
        time.sleep(0.1)  # the last lines
        return code, time.monotonic() - start


def test_sigint_while_connecting_exits_at_once_with_0() -> None:
    # No SITL on this instance: the link waits up to link.connect_timeout_s (10 s).
    companion = Companion(free_instance())
    companion.wait_line("NMPC ready", 120)
    time.sleep(0.5)  # in the connect's wait for a HEARTBEAT
    code, wall_s = companion.interrupt(timeout_s=20)
    log = "\n".join(companion.lines)
    assert code == 0, log
    assert wall_s < 5.0, log  # the connect timeout is 10 s
    assert "handing back" not in log and " ERROR " not in log, log


@pytest.mark.timeout(120)
def test_a_stop_while_servoing_hands_back_and_logs_no_error() -> None:
    with running_sitl(scenario="paper", speed=2.0) as sitl:
        companion = Companion(sitl.instance)
        try:
            companion.wait_line("-> servoing", 90)
            time.sleep(1.0)
            code, _ = companion.interrupt(timeout_s=30)
        finally:
            companion.proc.kill()
    log = "\n".join(companion.lines)
    assert code == 0, log
    assert "handing back" in log and "-> done" in log, log
    assert [line for line in companion.lines if " ERROR " in line] == [], log
