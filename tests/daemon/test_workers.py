"""The daemon's worker executor: ordered, propagates errors, never holds up process exit."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time

import pytest

from companion.workers import DaemonExecutor


def test_runs_in_order_and_propagates_exceptions():
    ex = DaemonExecutor("t")
    out: list[int] = []
    futs = [ex.submit(out.append, i) for i in range(20)]
    for f in futs:
        f.result(timeout=5)
    assert out == list(range(20))
    with pytest.raises(ZeroDivisionError):
        ex.submit(lambda: 1 / 0).result(timeout=5)
    ex.shutdown()
    with pytest.raises(RuntimeError):
        ex.submit(print)


def test_works_with_asyncio_run_in_executor():
    async def main() -> int:
        ex = DaemonExecutor("t")
        loop = asyncio.get_running_loop()
        value = await loop.run_in_executor(ex, lambda: threading.current_thread().daemon)
        ex.shutdown()
        return value

    assert asyncio.run(main()) is True


def test_a_stuck_call_does_not_keep_the_process_alive():
    code = (
        "import time, sys\n"
        "from companion.workers import DaemonExecutor\n"
        "ex = DaemonExecutor('stuck')\n"
        "ex.submit(time.sleep, 600)\n"
        "ex.shutdown(wait=False, cancel_futures=True)\n"
        "sys.exit(3)\n"
    )
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], timeout=30)
    assert proc.returncode == 3
    assert time.monotonic() - t0 < 10


def test_join_waits_for_the_running_call_and_is_bounded():
    ex = DaemonExecutor("t")
    started, done = threading.Event(), threading.Event()
    ex.submit(lambda: (started.set(), time.sleep(0.2), done.set()))
    assert started.wait(5.0)  # running, so shutdown's cancel_futures cannot drop it
    ex.shutdown(wait=False, cancel_futures=True)
    assert ex.join(5.0) and done.is_set()  # the running call finished, the thread ended
    stuck = DaemonExecutor("stuck")
    release = threading.Event()
    stuck.submit(release.wait, 30)
    stuck.shutdown(wait=False)
    t0 = time.monotonic()
    assert not stuck.join(0.2)  # still busy: join gives up after its timeout
    assert 0.15 < time.monotonic() - t0 < 2.0
    release.set()
    assert stuck.join(5.0)
