"""A one-thread executor whose thread is a daemon, for work that must never hold up exit.

``ThreadPoolExecutor`` joins its workers when the interpreter exits, so one stuck native call
(a solver that never returns) would keep the companion alive after it has handed the vehicle
back. This executor's thread is a daemon: the process exits whatever it is doing.

But a daemon thread still inside a native call (OpenCV, CasADi) when the interpreter
finalizes aborts the whole process: Python ends it with ``pthread_exit`` as it wakes, and the
unwind through C++ frames calls ``std::terminate``. So the owner waits for the running call
with :meth:`DaemonExecutor.join`, bounded, after :meth:`~DaemonExecutor.shutdown`.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any


class DaemonExecutor(Executor):
    """Runs submitted calls one at a time, in order, on one daemon thread."""

    def __init__(self, name: str) -> None:
        self._queue: queue.SimpleQueue[tuple[Future[Any], Callable[..., Any], tuple, dict] | None]
        self._queue = queue.SimpleQueue()
        self._closed = False
        self.name = name
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        if self._closed:
            raise RuntimeError("executor is shut down")
        fut: Future[Any] = Future()
        self._queue.put((fut, fn, args, kwargs))
        return fut

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            fut, fn, args, kwargs = item
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # handed to the awaiting coroutine
                fut.set_exception(exc)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._closed = True
        if cancel_futures:
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    item[0].cancel()
        self._queue.put(None)
        if wait:
            self._thread.join()

    def join(self, timeout_s: float) -> bool:
        """After :meth:`shutdown`: wait up to ``timeout_s`` (s) for the call still running;
        True when the thread has ended."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
