"""A CPU quota for one process, as a cgroup (the v1 ``cpu`` controller, or v2's ``cpu.max``):
what a busy or small companion computer leaves the companion, for the loaded benchmark.

``CpuQuota(0.3, name)`` makes the group (30 % of one CPU per 100 ms period); pass
``quota.join`` as a ``subprocess.Popen`` ``preexec_fn`` to start a process inside it, and
``close()`` removes it once its processes have ended. Needs write access to the cgroup file
system (root in a container); RuntimeError otherwise.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

PERIOD_US = 100_000
V1 = Path("/sys/fs/cgroup/cpu")
V2 = Path("/sys/fs/cgroup/unified")


class CpuQuota:
    def __init__(self, fraction: float, name: str) -> None:
        if not fraction > 0:
            raise ValueError(f"CPU quota {fraction} must be > 0")
        quota_us = int(fraction * PERIOD_US)
        if (V1 / "cpu.cfs_quota_us").exists():
            self.path = V1 / "ibvs-bench" / name
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / "cpu.cfs_period_us").write_text(str(PERIOD_US))
            (self.path / "cpu.cfs_quota_us").write_text(str(quota_us))
            self._procs = self.path / "tasks"
        elif (V2 / "cgroup.controllers").exists():
            self.path = V2 / "ibvs-bench" / name
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / "cpu.max").write_text(f"{quota_us} {PERIOD_US}")
            self._procs = self.path / "cgroup.procs"
        else:
            raise RuntimeError("no writable cgroup cpu controller here")

    def join(self) -> None:
        """Move the calling process into the group (a ``preexec_fn``: the child, pre-exec)."""
        with open(self._procs, "w") as fh:
            fh.write(str(os.getpid()))

    def close(self) -> None:
        """Remove the group (its processes must have ended)."""
        with contextlib.suppress(OSError):
            self.path.rmdir()
