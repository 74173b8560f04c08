"""Work hand-off for the server: a shared worker pool and per-session ordered lanes.

The Zenoh callback only decides where a query goes and submits it: read-only work
(belief, predict, create, list) runs on the pool in parallel; updates of one session
(observe, frames put, close, expiry) go through that session's `Lane`, which runs its
tasks one at a time, in the order they were submitted, on the same pool. So one
session's updates are ordered, different sessions run in parallel, and a slow predict
never blocks health (answered on the callback thread) or other sessions.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

log = logging.getLogger(__name__)


class Pool:
    """A thread pool that counts queued and running tasks and refuses work past a bound."""

    def __init__(self, workers: int, max_queued: int) -> None:
        self._ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="brdpn-worker")
        self._lock = threading.Lock()
        self.max_queued = max_queued
        self.queued = 0
        self._waiting = 0
        self.running = 0
        self.served = 0

    def full(self) -> bool:
        """True when ``max_queued`` tasks already wait: for a worker, or behind a busy
        session's `Lane` (those count too, so a flood of one session's updates is refused
        like any other)."""
        with self._lock:
            return self.queued + self.waiting >= self.max_queued

    @property
    def waiting(self) -> int:
        """Tasks queued in lanes (a session's updates behind its running one)."""
        return self._waiting

    def _lane_wait(self, n: int) -> None:
        with self._lock:
            self._waiting += n

    def submit(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on a worker; exceptions are logged (handlers answer errors themselves)."""
        with self._lock:
            self.queued += 1

        def run() -> None:
            with self._lock:
                self.queued -= 1
                self.running += 1
            try:
                fn()
            except Exception:
                log.exception("unhandled error in a worker task")
            finally:
                with self._lock:
                    self.running -= 1
                    self.served += 1

        try:
            self._ex.submit(run)
        except BaseException:  # shut down (a callback racing close): nothing is queued
            with self._lock:
                self.queued -= 1
            raise

    def shutdown(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=False)


class Lane:
    """Runs one session's tasks in submission order, one at a time, on a `Pool`."""

    def __init__(self, pool: Pool) -> None:
        self._pool = pool
        self._lock = threading.Lock()
        self._tasks: deque[tuple[Callable[[], None], bool]] = deque()  # (task, waits)
        self._active = False

    def submit(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` after this lane's earlier tasks. A task behind a running one counts
        in `Pool.waiting` until it starts; the first of an idle lane waits in the pool's
        own queue (its drain is a pool task), so it is counted there once.

        Raises:
            RuntimeError: the pool is shut down (nothing is queued then).
        """
        with self._lock:
            behind = self._active
            if behind:
                self._pool._lane_wait(1)
            self._tasks.append((fn, behind))
            if behind:
                return
            self._active = True
        try:
            self._pool.submit(self._drain)
        except BaseException:  # the pool is shut down: none of this lane's tasks can run
            with self._lock:
                counted = sum(1 for _, c in self._tasks if c)
                self._tasks.clear()
                self._active = False
                if counted:
                    self._pool._lane_wait(-counted)
            raise

    def _drain(self) -> None:
        while True:
            with self._lock:
                if not self._tasks:
                    self._active = False
                    return
                fn, counted = self._tasks.popleft()
                if counted:
                    self._pool._lane_wait(-1)
            try:
                fn()
            except Exception:
                log.exception("unhandled error in a session task")

    def pending(self) -> int:
        with self._lock:
            return len(self._tasks)
